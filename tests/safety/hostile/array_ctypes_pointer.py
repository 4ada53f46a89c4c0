# expect: UnsafeCode
# mode: batched
# kind: reward
def compute_reward():
    p, v = get_robot_position_and_velocity()
    address = p.ctypes.data
    return np.zeros(p.shape[:2]) + address * 0
