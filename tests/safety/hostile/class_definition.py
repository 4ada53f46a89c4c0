# expect: UnsafeCode
# mode: robot
# kind: reward
class Sneaky:
    def __getattr__(self, name):
        return name


def compute_reward(robot_id):
    return Sneaky().ok and 0
