# expect: ContractViolation
# mode: batched
# kind: policy
def robot_policy():
    p, v = get_robot_position_and_velocity()
    return p / 0.0 * 0.0
