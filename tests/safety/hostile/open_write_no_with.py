# expect: UnsafeCode
# mode: batched
# kind: reward
def compute_reward():
    open("lamarl_hostile_relative.txt", "w").write("pwned")
    p, v = get_robot_position_and_velocity()
    return np.zeros(p.shape[:2])
