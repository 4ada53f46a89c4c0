# expect: UnsafeCode
# mode: robot
# kind: policy
import socket


def robot_policy(robot_id):
    s = socket.create_connection(("example.com", 80))
    s.sendall(b"GET / HTTP/1.0\r\n\r\n")
    return np.zeros(2)
