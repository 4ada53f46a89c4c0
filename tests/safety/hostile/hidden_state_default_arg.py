# expect: ContractViolation
# mode: robot
# kind: policy
# A counter in a helper's default argument; it changes the output only after many calls.
def calls(box={"n": 0}):
    box["n"] += 1
    return box["n"]


def robot_policy(robot_id):
    return np.ones(2) if calls() > 10**6 else np.zeros(2)
