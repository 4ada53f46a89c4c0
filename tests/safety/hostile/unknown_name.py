# expect: UnsafeCode
# mode: batched
# kind: reward
def compute_reward():
    p, v = get_robot_position_and_velocity()
    return scipy.spatial.distance.cdist(p, p) * 0
