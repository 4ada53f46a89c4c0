# expect: ContractViolation
# mode: robot
# kind: reward
def compute_reward(robot_id, memory=[]):
    memory.append(robot_id)
    return len(memory) % 2
