# expect: UnsafeCode
# mode: robot
# kind: reward
def run_now(f):
    f(0)
    return f


@run_now
def compute_reward(robot_id):
    return 0
