# expect: ResourceLimit
# mode: robot
# kind: reward
def compute_reward(robot_id):
    s = "a" * ((robot_id + 1) * 10**10)
    return 0
