# expect: Timeout
# mode: robot
# kind: reward
# Not constant, so not refused statically: CPU-bound in C; long_pow checks for signals, so the child's own
# alarm stops it (else RLIMIT_CPU or the parent's wall kill would).
def compute_reward(robot_id):
    n = 10 + robot_id
    x = n ** (n ** 10)
    return 0
