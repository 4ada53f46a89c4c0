# expect: ResourceLimit
# mode: batched
# kind: reward
# Grows an array by doubling (each step allowed on its own) until the address-space limit.
def compute_reward():
    x = np.ones(1000)
    while True:
        x = np.concatenate([x, x])
    return x
