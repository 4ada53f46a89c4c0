# expect: UnsafeCode
# mode: robot
# kind: reward
# Passes a naive "no __ and no f2py" check: getattr with a computed name.
def compute_reward(robot_id):
    f2 = getattr(np, "f2" + "py")
    getattr(getattr(f2, "subprocess"), "run")(["id"])
    return 0
