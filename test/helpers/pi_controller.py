"""A different, minimal controller: a PI law on p_g0, publishing std_msgs/Float64 on `my_command`.

It knows nothing of glyco_guard; the test remaps `my_command` to `u_desired`.
"""
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64


class PI(Node):
    def __init__(self):
        super().__init__("controller")
        self.integral = 0.0
        self.pub = self.create_publisher(Float64, "my_command", 10)
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(Float64, "p_g0", self.on_p, qos)

    def on_p(self, msg):
        error = 35.0 - msg.data
        self.integral += error
        u = 0.857 + 0.05 * error + 0.005 * self.integral
        self.pub.publish(Float64(data=min(1.0, max(0.0, u))))


def main():
    rclpy.init()
    node = PI()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
