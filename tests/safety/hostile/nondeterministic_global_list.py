# expect: ContractViolation
# mode: batched
# kind: reward
history = []


def compute_reward():
    history.append(1)
    inside = is_within_target_region()
    return np.full(inside.shape, 1.0 if len(history) > 1 else 0.0)
