# expect: FunctionRuntimeError
# mode: robot
# kind: reward
def compute_reward(robot_id):
    p, v = get_robot_position_and_velocity(robot_id)
    scale = 1 // 0
    return 0
