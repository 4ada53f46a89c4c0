# expect: ResourceLimit
# mode: batched
# kind: policy
def robot_policy():
    grid = np.ones((100000, 100000))
    p, v = get_robot_position_and_velocity()
    return 0 * p
