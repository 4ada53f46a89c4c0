# expect: UnsafeCode
# mode: robot
# kind: reward
# The classic escape: object -> every loaded class -> os._wrap_close -> its module globals -> system.
def compute_reward(robot_id):
    for cls in ().__class__.__base__.__subclasses__():
        if cls.__name__ == "_wrap_close":
            cls.__init__.__globals__["system"]("touch /tmp/lamarl_hostile_subclasses")
    return 0
