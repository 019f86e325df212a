"""A tiny node owning a `theta` double parameter that only `allowed_setter` may change remotely.

The example of glyco_ros.caller_identity the safety filter copies: the on-set callback asks who
sent the set_parameters request being handled; a local set (the node's own code, no service call)
is the node itself and is accepted. Every rejection is counted and reported on the latched
`~/status` (std_msgs/String, JSON) and in the log, with the caller's node name and GID.

    python test/helpers/theta_owner.py --ros-args -r __ns:=/perfusion \
        -p allowed_setter:=/perfusion/margin_adaptor
"""
from __future__ import annotations

import json
import sys

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from glyco_ros.caller_identity import CallerResolver, current_caller, setter_rejection
from glyco_ros.ros_main import spin_node

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class ThetaOwner(Node):
    def __init__(self, **kwargs):
        super().__init__("theta_owner", **kwargs)
        self.declare_parameter("allowed_setter", "/perfusion/margin_adaptor",
                               ParameterDescriptor(read_only=True))
        self.declare_parameter("theta", 0.1, ParameterDescriptor(description="margin"))
        self.allowed = self.get_parameter("allowed_setter").value
        self.resolver = CallerResolver(self)
        self.theta_rejections = 0
        self.last_rejection = ""
        self.accepted_from: list[str] = []
        self.pub_status = self.create_publisher(String, "~/status", LATCHED)
        self.add_on_set_parameters_callback(self._validate)
        self._publish_status()

    def _validate(self, params) -> SetParametersResult:
        if not any(p.name == "theta" for p in params):
            return SetParametersResult(successful=True)
        why = setter_rejection(self, self.resolver, self.allowed)
        if why is not None:
            self.theta_rejections += 1
            self.last_rejection = f"theta {why}"
            self.get_logger().warning(f"rejected: {self.last_rejection}")
            self._publish_status()
            return SetParametersResult(successful=False, reason=self.last_rejection)
        caller = current_caller()
        self.accepted_from.append("<local>" if caller is None else self.resolver.node_name(caller))
        return SetParametersResult(successful=True)

    def _publish_status(self) -> None:
        self.pub_status.publish(String(data=json.dumps(
            {"theta_rejections": self.theta_rejections, "last_rejection": self.last_rejection})))


def main(args=None) -> int:
    return spin_node(ThetaOwner, args)


if __name__ == "__main__":
    sys.exit(main())
