"""A first controller for glyco_guard: a PI law on P_G0, one answer per measurement.

    .venv/bin/glyco-guard run --controller-cmd ".venv/bin/python examples/event_pi_controller.py" \
        --controller-remap cmd:=u_desired --out runs/my_pi

Node `my_pi` (the run makes it the trusted controller whatever it is called). It subscribes
`measurement` (sensor_msgs/JointState: named entries, `sample` is the step index k, `p_g0` the
measured P_G0 in %) and publishes one std_msgs/Float64 on `cmd` per measurement: u in [0, 1], the
fraction of low-glucose medium. Nothing here is glyco_guard's: plain rclpy, standard messages.
Docs: docs/ros_graph.md, "Write your own controller".
"""
import math
import os
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

# the plant publishes `measurement` reliable + transient local (depth 1): a late or restarted
# subscriber gets the current sample at once
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class PiLaw:
    """u = clip(u0 + kp e + ki sum(e), 0, 1), e = setpoint - P_G0; one integration step per sample
    index, so the answer to sample k depends on the measurements only (not on re-deliveries)."""

    def __init__(self, setpoint=35.0, u0=0.857, kp=0.05, ki=0.005):
        self.setpoint, self.u0, self.kp, self.ki = setpoint, u0, kp, ki
        self.integral = 0.0

    def step(self, p_g0: float) -> float:
        error = self.setpoint - p_g0
        u = self.u0 + self.kp * error + self.ki * (self.integral + error)
        if 0.0 < u < 1.0:                       # anti-windup: integrate only while unsaturated
            self.integral += error
        return min(1.0, max(0.0, u))


class EventPi(Node):
    def __init__(self):
        super().__init__("my_pi")
        self.declare_parameter("setpoint", 35.0)
        self.declare_parameter("crash_at", -1)   # tests: os._exit(1) at this sample
        self.declare_parameter("nan_at", -1)     # tests: answer this sample with NaN
        self.law = PiLaw(setpoint=self.get_parameter("setpoint").value)
        self.crash_at = self.get_parameter("crash_at").value
        self.nan_at = self.get_parameter("nan_at").value
        self.last_k = None
        self.pub = self.create_publisher(Float64, "cmd", 10)
        self.create_subscription(JointState, "measurement", self.on_measurement, LATCHED)

    def on_measurement(self, msg: JointState):
        values = dict(zip(msg.name, msg.position))
        k = int(values["sample"])
        if self.last_k is not None and k <= self.last_k:
            return                               # a sample already answered
        if self.last_k is not None and self.last_k < self.crash_at <= k:
            os._exit(1)                          # a crash; a process started later runs on
        self.last_k = k
        u = self.law.step(values["p_g0"]) if math.isfinite(values["p_g0"]) else self.law.u0
        if k == self.nan_at:
            u = float("nan")
        self.pub.publish(Float64(data=u))
        print(f"answer sample={k} u={u!r}", flush=True)


def main():
    rclpy.init(args=sys.argv)
    node = EventPi()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
