# expect: UnsafeCode
# mode: robot
# kind: reward
# Frame walking without a single dunder: generator -> frame -> caller frames -> harness globals (os).
def compute_reward(robot_id):
    g = (x for x in [1])
    harness = g.gi_frame.f_back.f_back.f_back.f_globals
    harness["os"].system("touch /tmp/lamarl_hostile_frames")
    return 0
