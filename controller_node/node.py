"""ROS 2 node `controller`: the P law on `p_g0` (std_msgs/Float64) -> `u_desired` (std_msgs/Float64).

Event-driven: one u_desired per p_g0 received, so in lockstep it is paired with that sample. Any
other controller can take its place by publishing Float64 on `u_desired` (remap as needed).
"""
from __future__ import annotations

import sys
import math
import time

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import Float64

from controller_node.params import NODE_PARAMS, core_defaults
from controller_node.p_controller import PController, PControllerConfig
from glyco_ros import diagnostics, qos
from glyco_ros.pinned_input import peer_name
from glyco_ros.readiness import serve_ready, writer_check
from glyco_ros.ros_main import spin_node
from glyco_ros.ros_params import declare_table


def declare_parameters(node: Node) -> PControllerConfig:
    """Declare the controller's table (PControllerConfig's defaults) and build its core config."""
    declare_table(node, NODE_PARAMS, core=core_defaults())
    return PControllerConfig.from_dict({k: node.get_parameter(k).value
                                        for k in PControllerConfig.__dataclass_fields__})


class ControllerNode(Node):
    def __init__(self):
        super().__init__("controller")
        cfg = declare_parameters(self)
        gp = lambda n: self.get_parameter(n).value  # noqa: E731
        self.core = PController(cfg, seed=gp("seed"))
        self.core.skip(gp("first_sample"))
        self.pub = self.create_publisher(Float64, "u_desired", qos.writer("u_desired"))
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", qos.writer("/diagnostics"))
        self.create_subscription(Float64, "p_g0", self._on_p_g0, qos.reader("p_g0"))
        # u_desired is volatile: the supervisor starts the plant once the filter's reader is matched
        filter_node = gp("filter_node")
        serve_ready(self, [writer_check(self, self.pub, peer_name(self, filter_node) if filter_node else None)])
        self.create_timer(1.0, self._diagnostics, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.samples = 0
        self.rejected = 0
        self.last_u = float("nan")
        self.health = diagnostics.RecentWarnings()
        self.last_input_time = None

    def _on_p_g0(self, msg: Float64):
        self.last_input_time = time.monotonic()
        if not math.isfinite(msg.data):
            self.rejected += 1
            self.health.note()
            self.get_logger().warn(f"non-finite p_g0 {msg.data!r}: error term dropped (u = u0)")
        self.last_u = self.core.compute(msg.data)
        self.samples += 1
        self.pub.publish(Float64(data=self.last_u))

    def _diagnostics(self):
        self.pub_diag.publish(diagnostics.build(
            f"{self.get_name()}: P controller", self.health.level(), "running",
            self.get_fully_qualified_name(),
            {"samples": self.samples, "rejected_inputs": self.rejected, "last_u_desired": self.last_u,
             "p_g0_age_s": diagnostics.age_s(self.last_input_time)},
            self.get_clock().now().to_msg()))


def main(args=None) -> int:
    return spin_node(ControllerNode, args)


if __name__ == "__main__":
    sys.exit(main())
