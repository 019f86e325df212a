"""Publishes its wall clock (time.time()) on `skew_probe` at 10 Hz until stopped: run under the
clock-offset shim, a listener sees its skew and that it keeps delivering (test_clock_offset_shim)."""
import time

import rclpy
from rclpy.node import Node
from std_msgs.msg import Float64


def main() -> None:
    rclpy.init()
    node = Node("skewed_talker")
    pub = node.create_publisher(Float64, "skew_probe", 10)
    node.create_timer(0.1, lambda: pub.publish(Float64(data=time.time())))
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
