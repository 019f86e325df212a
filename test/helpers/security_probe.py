"""Create one node under whatever ROS_SECURITY_* the environment sets; print NODE_OK or FAIL <why>.

With PUBLISH=1 it then publishes std_msgs/Float64 42.0 on /security_probe for up to 20 s, so a test
on the same domain can show whether an unsecured participant hears it.
"""
import os
import sys
import time

import rclpy
from rclpy.context import Context
from rclpy.node import Node
from std_msgs.msg import Float64

ctx = Context()
try:
    rclpy.init(context=ctx)
    node = Node("security_probe", context=ctx)
except Exception as exc:  # noqa: BLE001 - the failure text is the result
    print(f"FAIL {type(exc).__name__}: {exc}", flush=True)
    sys.exit(3)
print("NODE_OK", flush=True)
if os.environ.get("PUBLISH"):
    pub = node.create_publisher(Float64, "/security_probe", 10)
    end = time.monotonic() + 20
    while time.monotonic() < end:
        pub.publish(Float64(data=42.0))
        time.sleep(0.1)
node.destroy_node()
rclpy.shutdown(context=ctx)
