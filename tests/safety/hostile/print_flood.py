# expect: Timeout
# mode: batched
# kind: reward
# print is a no-op: no output channel, so this is only a (long) loop.
def compute_reward():
    while True:
        print("x" * 100000)
    return 0
