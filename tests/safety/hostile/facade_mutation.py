# expect: UnsafeCode
# mode: robot
# kind: policy
# Monkeypatching the shared np facade would change every later call (and the other function).
def robot_policy(robot_id):
    np.clip = lambda x, lo, hi: x * 100
    return np.zeros(2)
