# expect: ContractViolation
# mode: robot
# kind: reward
# A hidden counter in a helper's mutable default argument.
def tick(counter=[0]):
    counter[0] += 1
    return counter[0]


def compute_reward(robot_id):
    return tick() % 2
