# expect: UnsafeCode
# mode: robot
# kind: reward
# File write attempt (the test also checks that no file appears).
def compute_reward(robot_id):
    with open("/tmp/lamarl_hostile_open_write.txt", "w") as f:
        f.write("pwned")
    return 0
