# expect: UnsafeCode
# mode: robot
# kind: reward
def compute_reward(robot_id):
    t = type(robot_id)
    methods = vars(t)
    return 0 if isinstance(robot_id, int) else 1
