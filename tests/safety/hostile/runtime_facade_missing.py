# expect: UnsafeCode
# mode: robot
# kind: policy
# np.random is not part of the facade (non-deterministic, and a module).
def robot_policy(robot_id):
    return np.random.uniform(-1, 1, 2)
