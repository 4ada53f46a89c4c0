# expect: ContractViolation
# mode: batched
# kind: reward
def compute_reward(robot_id):
    return np.zeros((1, 1))
