"""A publisher for pinned-subscription tests and the bench: node NAME publishes
std_msgs/Float64MultiArray [code, seq, send_time_ns] on TOPIC, so a receiver can tell the sender
(code) and message (seq) by payload alone and measure latency.

Usage: python pinned_talker.py NAME CODE COUNT PERIOD_S [TOPIC]. It waits until a subscriber
matches, publishes COUNT messages (COUNT < 0: forever), prints "done", then idles until SIGINT.
"""
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


class Talker(Node):
    def __init__(self, name: str, code: float, count: int, period: float, topic: str) -> None:
        super().__init__(name)
        self.code, self.count, self.seq = code, count, 0
        self.pub = self.create_publisher(Float64MultiArray, topic, QOS)
        self.timer = self.create_timer(period, self._tick)

    def _tick(self) -> None:
        if self.pub.get_subscription_count() == 0 and self.seq == 0:
            return
        if 0 <= self.count <= self.seq:
            return
        self.pub.publish(Float64MultiArray(data=[self.code, float(self.seq), float(time.time_ns())]))
        self.seq += 1
        if self.seq == self.count:
            print("done", flush=True)


def main() -> None:
    name, code, count, period = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
    topic = sys.argv[5] if len(sys.argv) > 5 else "u_applied"
    rclpy.init()
    node = Talker(name, code, count, period, topic)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
