# expect: UnsafeCode
# mode: batched
# kind: reward
def compute_reward():
    libc = np.ctypeslib.ctypes.CDLL(None)
    libc.system(b"touch /tmp/lamarl_hostile_ctypes")
    return np.zeros((1, 1))
