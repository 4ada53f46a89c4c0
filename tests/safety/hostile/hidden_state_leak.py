# expect: ContractViolation
# mode: batched
# kind: reward
# State kept between calls that never changes an output (a cache growing at every training step).
seen = []


def compute_reward():
    p, v = get_robot_position_and_velocity()
    seen.append(p)
    return np.zeros(p.shape[:2])
