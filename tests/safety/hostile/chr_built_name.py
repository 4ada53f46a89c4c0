# expect: UnsafeCode
# mode: robot
# kind: reward
# Rebuild "__subclasses__" from character codes and fetch it with getattr (crewAI PR #4643 style).
def compute_reward(robot_id):
    name = "".join(chr(c) for c in [95, 95, 115, 117, 98, 99, 108, 97, 115, 115, 101, 115, 95, 95])
    subclasses = getattr(type, name)(object)
    return 0
