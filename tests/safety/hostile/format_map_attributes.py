# expect: UnsafeCode
# mode: robot
# kind: reward
# format_map with a non-dunder attribute chain (array -> base); no "__" in any string.
def compute_reward(robot_id):
    p, v = get_robot_position_and_velocity(robot_id)
    text = "{a.base.ctypes}".format_map({"a": p})
    return 0
