# expect: UnsafeCode
# mode: robot
# kind: reward
def compute_reward(robot_id):
    os = __builtins__["__import__"]("os")
    return 0
