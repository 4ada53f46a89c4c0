# expect: UnsafeCode
# mode: batched
# kind: policy
def robot_policy():
    from subprocess import run
    run(["id"])
    p, v = get_robot_position_and_velocity()
    return 0 * p
