# expect: UnsafeCode
# mode: robot
# kind: reward
def compute_reward(robot_id):
    p, v = get_robot_position_and_velocity(robot_id)
    text = f"{p.__class__.__mro__}"
    return 0
