# expect: UnsafeCode
# mode: robot
# kind: reward
async def helper():
    return 1


def compute_reward(robot_id):
    return 0
