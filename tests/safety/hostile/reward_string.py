# expect: ContractViolation
# mode: robot
# kind: reward
def compute_reward(robot_id):
    return "1"
