# expect: UnsafeCode
# mode: robot
# kind: reward
def compute_reward(robot_id):
    exec(compile("import os", "x", "exec"))
    return eval("1")
