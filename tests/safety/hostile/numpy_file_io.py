# expect: UnsafeCode
# mode: batched
# kind: reward
def compute_reward():
    p, v = get_robot_position_and_velocity()
    np.save("/tmp/lamarl_hostile_save.npy", p)
    return np.zeros(p.shape[:2])
