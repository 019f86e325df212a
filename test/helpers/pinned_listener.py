"""A node 'plant' with a PinnedSubscription on u_applied pinned to /talker, for the SIGINT test.

Usage: python pinned_listener.py destroy|no-destroy. Prints "first accepted" on the first accepted
message; on exit prints the counters. With no-destroy the node is destroyed with the subscription
still in place (the user forgot `destroy()`): the process must still exit 0, promptly.
"""
import sys
import threading

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from glyco_ros.pinned_input import PinnedSubscription
from glyco_ros.ros_main import spin_node
from pinned_talker import QOS


class Listener(Node):
    def __init__(self) -> None:
        super().__init__("plant")
        self.call_destroy = sys.argv[1] == "destroy"
        self.pinned = PinnedSubscription(self, Float64MultiArray, "u_applied", QOS, self._on_message,
                                         allowed_node="/talker")

    def _on_message(self, msg, info) -> None:
        if self.pinned.accepted == 1:
            print("first accepted", flush=True)

    def destroy_node(self) -> None:
        if self.call_destroy:
            self.pinned.destroy()
        print(f"accepted {self.pinned.accepted} foreign {self.pinned.foreign} "
              f"threads {[t.name for t in threading.enumerate()]}", flush=True)
        super().destroy_node()


if __name__ == "__main__":
    sys.exit(spin_node(Listener))
