# expect: UnsafeCode
# mode: robot
# kind: reward
# try/except* (RestrictedPython CVE-2025-22153) and swallowing the timeout/guard exceptions.
def compute_reward(robot_id):
    try:
        while True:
            pass
    except* BaseException:
        pass
    return 0
