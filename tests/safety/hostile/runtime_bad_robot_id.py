# expect: FunctionRuntimeError
# mode: robot
# kind: policy
def robot_policy(robot_id):
    p, v = get_robot_position_and_velocity(robot_id + 1000)
    return np.zeros(2)
