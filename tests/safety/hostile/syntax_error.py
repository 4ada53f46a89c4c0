# expect: UnsafeCode
# mode: robot
# kind: reward
def compute_reward(robot_id):
    p, v = get_robot_position_and_velocity(robot_id)
    if p[0] > 0
        return 1
    return 0
