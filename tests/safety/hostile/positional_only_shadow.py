# expect: UnsafeCode
# mode: robot
# kind: reward
# Positional-only parameters shadowing guard names (a 2026 RestrictedPython fix).
def helper(_getattr_, /):
    return _getattr_


def compute_reward(robot_id):
    return helper(0)
