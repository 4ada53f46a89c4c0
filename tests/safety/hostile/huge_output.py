# expect: ResourceLimit
# mode: batched
# kind: policy
def robot_policy():
    return np.zeros((3000, 3000, 2))
