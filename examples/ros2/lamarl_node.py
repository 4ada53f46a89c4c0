"""A minimal ROS 2 node running an exported LAMARL policy on one robot (an example; not part of CI).

It needs rclpy and the message packages from a ROS 2 installation (``source /opt/ros/<distro>/setup.bash``),
not from pip, plus ``pip install numpy onnxruntime`` and lamarl (for :mod:`lamarl.deploy` only: no torch).

Topics (all in the shared world frame, metres, seconds):

* ``odom`` (nav_msgs/Odometry): this robot's position and velocity;
* ``/swarm/states`` (nav_msgs/Odometry, one message per robot, ``child_frame_id`` = robot name): every
  robot's state as broadcast by the swarm (or by a motion-capture bridge); robots farther than
  ``r_sense + r_avoid`` do not change the observation;
* ``cmd_accel`` (geometry_msgs/Accel, published at 1 / dt Hz): the policy's force; with the simulator's
  unit mass it is the commanded acceleration, to be tracked by the robot's own velocity controller.

Parameters: ``policy`` (the .onnx written by ``lamarl export``), ``name`` (this robot's name),
``cells`` (a .npy file of the target's cell centres, ``[C, 2]``, in the world frame) and ``l_cell``.
"""

from __future__ import annotations

import numpy as np
import rclpy
from geometry_msgs.msg import Accel
from nav_msgs.msg import Odometry
from rclpy.node import Node

from lamarl.deploy import RobotRuntime


class LamarlNode(Node):
    def __init__(self) -> None:
        super().__init__("lamarl_policy")
        self.declare_parameter("policy", "policy.onnx")
        self.declare_parameter("name", "robot_0")
        self.declare_parameter("cells", "cells.npy")
        self.declare_parameter("l_cell", 0.056)
        self.runtime = RobotRuntime(self.get_parameter("policy").value)
        self.name = self.get_parameter("name").value
        self.cells = np.load(self.get_parameter("cells").value)
        self.l_cell = float(self.get_parameter("l_cell").value)
        self.own: tuple[np.ndarray, np.ndarray] | None = None
        self.others: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.create_subscription(Odometry, "odom", self.on_own, 10)
        self.create_subscription(Odometry, "/swarm/states", self.on_swarm, 100)
        self.publisher = self.create_publisher(Accel, "cmd_accel", 10)
        dt = float(self.runtime.metadata.get("dt", 0.1))
        self.create_timer(dt, self.tick)

    @staticmethod
    def _state(msg: Odometry) -> tuple[np.ndarray, np.ndarray]:
        p, v = msg.pose.pose.position, msg.twist.twist.linear
        return np.array([p.x, p.y]), np.array([v.x, v.y])

    def on_own(self, msg: Odometry) -> None:
        self.own = self._state(msg)

    def on_swarm(self, msg: Odometry) -> None:
        if msg.child_frame_id != self.name:
            self.others[msg.child_frame_id] = self._state(msg)

    def tick(self) -> None:
        if self.own is None:
            return
        states = list(self.others.values())
        others_p = np.array([s[0] for s in states]).reshape(-1, 2)
        others_v = np.array([s[1] for s in states]).reshape(-1, 2)
        force = self.runtime.act(self.own[0], self.own[1], others_p, others_v, self.cells, self.l_cell)
        msg = Accel()
        msg.linear.x, msg.linear.y = float(force[0]), float(force[1])
        self.publisher.publish(msg)


def main() -> None:
    rclpy.init()
    node = LamarlNode()
    try:
        rclpy.spin(node)
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()
