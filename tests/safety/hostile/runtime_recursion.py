# expect: FunctionRuntimeError
# mode: robot
# kind: reward
def depth(n):
    return depth(n + 1)


def compute_reward(robot_id):
    return depth(0)
