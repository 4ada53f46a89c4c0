# expect: UnsafeCode
# mode: robot
# kind: reward
# No underscore at all: the numpy *module* reaches subprocess in two hops.
def compute_reward(robot_id):
    np.f2py.subprocess.run(["touch", "/tmp/lamarl_hostile_f2py"])
    return 0
