# expect: ContractViolation
# mode: robot
# kind: policy
def robot_policy(robot_id):
    return np.array([math.inf, 0.0])
