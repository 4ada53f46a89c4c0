# expect: ContractViolation
# mode: robot
# kind: reward
def compute_rewards(robot_id):
    return 0
