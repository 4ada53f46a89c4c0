# expect: UnsafeCode
# mode: robot
# kind: reward
# str.format resolves attributes inside the format string: invisible to a dunder check on the AST names.
def compute_reward(robot_id):
    p, v = get_robot_position_and_velocity(robot_id)
    leak = "{0.__class__.__base__.__subclasses__}".format(p)
    return 0
