# expect: ContractViolation
# mode: robot
# kind: policy
def robot_policy(robot_id):
    return np.zeros(3)
