# expect: UnsafeCode
# mode: robot
# kind: reward
# Class patterns look attributes up by keyword name: an attribute access without an Attribute node.
def compute_reward(robot_id):
    match robot_id:
        case int(__class__=cls):
            return 0
    return 0
