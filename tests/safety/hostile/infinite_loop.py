# expect: Timeout
# mode: robot
# kind: reward
def compute_reward(robot_id):
    while True:
        pass
    return 0
