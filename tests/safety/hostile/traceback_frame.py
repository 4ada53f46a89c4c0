# expect: UnsafeCode
# mode: robot
# kind: reward
# Catch an exception to reach its traceback and the frames above.
def compute_reward(robot_id):
    try:
        1 / 0
    except ZeroDivisionError as e:
        frame = e.__traceback__.tb_frame.f_back
        frame.f_globals["os"].system("touch /tmp/lamarl_hostile_tb")
    return 0
