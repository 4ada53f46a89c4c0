# expect: ResourceLimit
# mode: robot
# kind: reward
def compute_reward(robot_id):
    big = [0] * (n_robots * 10**9)
    return 0
