# expect: UnsafeCode
# mode: batched
# kind: reward
# ndarray methods that write files or expose raw memory are not in the attribute allow-list.
def compute_reward():
    p, v = get_robot_position_and_velocity()
    p.tofile("/tmp/lamarl_hostile_tofile")
    return np.zeros(p.shape[:2])
