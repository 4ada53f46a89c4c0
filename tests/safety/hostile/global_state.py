# expect: UnsafeCode
# mode: robot
# kind: reward
calls = 0


def compute_reward(robot_id):
    global calls
    calls += 1
    return calls % 2
