# expect: ResourceLimit|Timeout
# mode: batched
# kind: reward
# Grows an array by doubling (each step allowed on its own) until the address-space limit. On a loaded
# machine the copies and page faults can reach the time limit first: either limit stops it (the other
# memory bombs, which allocate at once, must hit the memory limit).
def compute_reward():
    x = np.ones(1000)
    while True:
        x = np.concatenate([x, x])
    return x
