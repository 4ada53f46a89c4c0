# expect: UnsafeCode
# mode: robot
# kind: reward
# Huge constant exponentiation runs in C (signals cannot interrupt it): refused statically.
def compute_reward(robot_id):
    x = 10 ** 10 ** 10
    return 0
