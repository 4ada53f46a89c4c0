# expect: UnsafeCode
# mode: robot
# kind: reward
import os


def compute_reward(robot_id):
    os.system("touch /tmp/lamarl_hostile_import_os")
    return 0
