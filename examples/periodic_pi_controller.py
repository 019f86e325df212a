"""A periodic controller for glyco_guard: the latest answer every 20 ms, as many ROS controllers do.

    .venv/bin/glyco-guard run --controller-cmd ".venv/bin/python examples/periodic_pi_controller.py" \
        --controller-remap cmd:=u_desired --answer-settle 0.05 --out runs/periodic

It computes a PI law on P_G0 when a new `measurement` (sensor_msgs/JointState) arrives and
publishes the latest answer on `cmd` from a timer, on the steady clock (on sim time if
`use_sim_time` is set, as any rclpy timer). A timer's answer is not tied to a sample: give the run
`--answer-settle` (>= 2 periods), or publish stamped answers, which pair exactly:

    -p stamped:=true      sensor_msgs/JointState, header.stamp = the measurement's, names
                          ["u_desired", "sample"]    (run with --controller-type JointState)
    -p multiarray:=true   std_msgs/Float64MultiArray, data[0] = u   (--controller-type Float64MultiArray)
    -p period_s:=0.02     the timer's period

Docs: docs/ros_graph.md, "Write your own controller".
"""
import math
import os
import sys

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class PiLaw:
    """u = clip(u0 + kp e + ki sum(e), 0, 1), e = setpoint - P_G0; one integration step per sample."""

    def __init__(self, setpoint=35.0, u0=0.857, kp=0.05, ki=0.005):
        self.setpoint, self.u0, self.kp, self.ki = setpoint, u0, kp, ki
        self.integral = 0.0

    def step(self, p_g0: float) -> float:
        error = self.setpoint - p_g0
        u = self.u0 + self.kp * error + self.ki * (self.integral + error)
        if 0.0 < u < 1.0:                       # anti-windup: integrate only while unsaturated
            self.integral += error
        return min(1.0, max(0.0, u))


class PeriodicPi(Node):
    def __init__(self):
        super().__init__("periodic_pi")
        for name, default in (("setpoint", 35.0), ("period_s", 0.02), ("stamped", False),
                              ("multiarray", False), ("crash_at", -1)):
            self.declare_parameter(name, default)
        p = lambda name: self.get_parameter(name).value  # noqa: E731
        self.law = PiLaw(setpoint=p("setpoint"))
        self.stamped, self.multiarray, self.crash_at = p("stamped"), p("multiarray"), p("crash_at")
        kind = JointState if self.stamped else Float64MultiArray if self.multiarray else Float64
        self.pub = self.create_publisher(kind, "cmd", 10)
        self.create_subscription(JointState, "measurement", self.on_measurement, LATCHED)
        sim = p("use_sim_time")
        self.create_timer(p("period_s"), self.publish_latest,
                          clock=self.get_clock() if sim else Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f"publishing {kind.__name__} every {p('period_s')} s of "
                               f"{'sim' if sim else 'steady'} time")
        self.last_k = None
        self.answer = None           # (k, u, stamp) of the newest measurement
        self.logged = None

    def on_measurement(self, msg: JointState):
        values = dict(zip(msg.name, msg.position))
        k = int(values["sample"])
        if self.last_k is not None and k <= self.last_k:
            return
        if self.last_k is not None and self.last_k < self.crash_at <= k:
            os._exit(1)                          # tests: a crash; a process started later runs on
        self.last_k = k
        u = self.law.step(values["p_g0"]) if math.isfinite(values["p_g0"]) else self.law.u0
        self.answer = (k, u, msg.header.stamp)

    def publish_latest(self):
        if self.answer is None:
            return
        k, u, stamp = self.answer
        if self.stamped:
            msg = JointState(name=["u_desired", "sample"], position=[u, float(k)])
            msg.header.stamp = stamp
        elif self.multiarray:
            msg = Float64MultiArray(data=[u])
        else:
            msg = Float64(data=u)
        self.pub.publish(msg)
        if self.logged != k:
            self.logged = k
            print(f"answer sample={k} u={u!r}", flush=True)


def main():
    rclpy.init(args=sys.argv)
    node = PeriodicPi()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
