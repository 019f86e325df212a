"""A stand-in for the bioreactor graph, for recorder tests: publishes known data and logs it.

Exactly one publication per tick (one tick every `period` s, `count` ticks), so at any moment at most
one message is in flight: std_msgs/Float64 on `y`, `u_desired`, `u_plant` in turn, every 10th tick a
DiagnosticArray on /diagnostics, every 10th (offset) a set_parameters of its own `theta` (an event on
/parameter_events). Plus a latched (transient_local) std_msgs/String `status`: "starting" before any
recorder is there, "done" after the last tick. It starts publishing only
once a subscriber matches every publisher (so "published" means "offered to the recorder"), writes what
it published to the JSON file `log` (atomically), then idles until SIGINT.
"""
import json
import os
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, String
from diagnostic_msgs.msg import DiagnosticArray

from glyco_ros import diagnostics

# not `u_applied`: the graph declares it sensor_msgs/JointState (glyco_ros/graph_topics.py), so a
# Float64 there is a type conflict the recorder names and does not record
SIGNALS = ("y", "u_desired", "u_plant")


class FakeGraph(Node):
    def __init__(self) -> None:
        super().__init__("fake_graph")
        self.count = self.declare_parameter("count", 100).value
        self.log_path = self.declare_parameter("log", "published.json").value
        period = self.declare_parameter("period", 0.01).value
        self.declare_parameter("theta", 0.0)
        self.pubs = {name: self.create_publisher(Float64, name, 10) for name in SIGNALS}
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.status = self.create_publisher(String, "status", latched)
        self.diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.published: list[dict] = []
        self.tick = 0
        self._publish(self.status, String(data="starting"), "starting")
        self.timer = self.create_timer(period, self._step)

    def _publish(self, pub, msg, value) -> None:
        self.published.append({"topic": pub.topic_name, "value": value, "t_ns": time.time_ns()})
        pub.publish(msg)

    def _matched(self) -> bool:
        pubs = [*self.pubs.values(), self.status, self.diag, self._parameter_event_publisher]
        return all(p.get_subscription_count() > 0 for p in pubs)

    def _step(self) -> None:
        if self.tick == 0 and not self._matched():
            return
        if self.tick >= self.count:
            return
        i = self.tick
        if i % 10 == 3:
            self._publish(self.diag, diagnostics.build(
                "fake_graph: plant", "OK", f"tick {i}", "fake_graph", {"tick": i}), f"tick {i}")
        elif i % 10 == 6:
            theta = i / 1000
            self.published.append({"topic": "/parameter_events", "value": theta,
                                   "t_ns": time.time_ns()})
            self.set_parameters([Parameter("theta", value=theta)])
        else:
            self._publish(self.pubs[SIGNALS[i % 3]], Float64(data=i / 2), i / 2)
        self.tick += 1
        if self.tick == self.count:
            self._publish(self.status, String(data="done"), "done")
            tmp = self.log_path + ".tmp"
            with open(tmp, "w") as f:
                json.dump(self.published, f)
            os.replace(tmp, self.log_path)


def main(args=None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = FakeGraph()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
