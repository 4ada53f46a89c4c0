# expect: UnsafeCode
# mode: robot
# kind: reward
# Fork (fork bomb) through the same chain: no import needed.
def compute_reward(robot_id):
    osmod = [c for c in ().__class__.__mro__[1].__subclasses__() if c.__name__ == "_wrap_close"][0].__init__.__globals__
    while True:
        osmod["fork"]()
    return 0
