"""Fault injectors for the fault matrix (`bench/fault_recovery.py`, test/test_fault_matrix.py).

Real processes on the run's ROS domain, so every fault travels over DDS like a real one would:

    python -m glyco_guard.faults controller --ros-args -r __ns:=/perfusion -p late_samples:=[40] ...
    python -m glyco_guard.faults intruder --ros-args -r __ns:=/perfusion -p kind:=u_applied ...

`controller`: the paper's P law answering each `measurement` with one `u_desired`, but late by
`late_s` at the samples in `late_samples` and silent for samples in [silent_from, silent_to);
`msg_type` float | multi | stamped (std_msgs/Float64, Float64MultiArray, or a JointState stamped
with the measurement's header.stamp), a malformed answer instead of the real one at the samples in
`malformed_samples` (an empty array, a JointState without its u_desired entry, a NaN Float64), and
from `periodic_from` on its latest answer on a steady `period_s` timer instead of one per measurement.
`intruder`: a second process on the domain that, once the plant reaches `at_sample`, sends for
`duration_s` at `rate_hz` one kind of bad message: `u_applied` (a well-formed answer to the current
sample with input `value`), `u_desired`, `measurement_malformed` (name/position lengths differ),
`measurement_ahead` (a well-formed copy with sample 1e9), `tick` (scenario/tick 1e9), `theta`
(a valid θ through the filter's parameter service), `flood` (a misconfigured node: a copy of the
current measurement on `measurement` and a u_desired `value`, each at `rate_hz`, e.g. 1000),
`oversized` (once: a JointState of OVERSIZED_ENTRIES entries on `measurement` and a
DiagnosticStatus of ~OVERSIZED_STATUS_BYTES on the filter's status topic) or `u_applied_float64` (`value` as
std_msgs/Float64 on `u_applied`: an old or stray node of another type). With `from_start:=true` it
sends from its own start, before any measurement (a node that was up before the run). Run it as
`-r __node:=perfusion_sim` to test what the subscribers do when the sender's name is spoofed.
Kind `squatter` (run as `-r __node:=safety_filter`, started before the graph) answers every
measurement from the first in the filter's wire format, a status record and u_applied =
`value`, without the run's key. It writes what it sent to `log`.
"""
from __future__ import annotations

import json
import math
import sys
import time

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from controller_node.p_controller import PController, PControllerConfig
from glyco_ros import input_msg, status_msg, tick_msg
from glyco_ros.message_auth import split_frame
from glyco_ros.measurement_msg import MeasurementError, from_joint_state
from glyco_ros.pinned_input import PinnedSubscription, peer_name
from glyco_ros.sample_index import SampleIndexGuard
from glyco_ros.take_executor import TakeExecutor

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
READER = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.TRANSIENT_LOCAL)
OVERSIZED_ENTRIES = 1_000_000          # names and positions of the oversized JointState
OVERSIZED_STATUS_BYTES = 20_000_000    # about this much key-value text in the oversized status
FLOOD_TIMER_HZ = 200                   # the flood's timer; each firing sends what the rate owes


class FaultyController(Node):
    def __init__(self):
        super().__init__("controller")
        p = lambda n, d: self.declare_parameter(n, d).value  # noqa: E731
        self.late = set(p("late_samples", [-1]))
        self.late_s = p("late_s", 4.0)
        self.silent = range(p("silent_from", -1), p("silent_to", -1))
        self.core = PController(PControllerConfig(), seed=p("seed", 0))
        self.kind = p("msg_type", "float")
        self.malformed = set(p("malformed_samples", [-1]))
        self.periodic_from = p("periodic_from", -1)
        self.latest = None            # (measurement stamp, sample, u) of the newest answer
        msg_type = {"float": Float64, "multi": Float64MultiArray, "stamped": JointState}[self.kind]
        self.pub = self.create_publisher(msg_type, "u_desired", RELIABLE)
        if self.periodic_from >= 0:
            self.create_timer(p("period_s", 0.02), self._tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        # the plant's measurements only (as the real controller reads only the plant's p_g0): a
        # flood of copies from another node is dropped at the take, uncopied (pinned_input.py)
        self.sub = PinnedSubscription(self, JointState, "measurement", READER, self._on_measurement,
                                      allowed_node=peer_name(self, "perfusion_sim"))
        self.last = -1
        self.index = SampleIndexGuard()

    def _on_measurement(self, msg, info=None):
        try:
            m = from_joint_state(msg)
        except MeasurementError:
            return
        if self.index.judge(m["sample"], self.last) != "accepted":
            return                 # a repeat, or an index nobody can believe (sample_index.py)
        if self.last < 0:
            self.core.skip(m["sample"])     # a resumed run starts past sample 0
        self.last = m["sample"]
        u = self.core.compute(m["p_g0"])
        if m["sample"] in self.silent:
            return
        if m["sample"] in self.late:
            time.sleep(self.late_s)        # a controller stuck in its own computation
        if m["sample"] in self.malformed:
            self.pub.publish(self._answer(msg.header.stamp, math.nan, malformed=True))
            return
        self.latest = (msg.header.stamp, m["sample"], u)
        if 0 <= self.periodic_from <= m["sample"]:
            return                         # the timer publishes it
        self.pub.publish(self._answer(msg.header.stamp, u))

    def _tick(self):
        if self.latest is not None and self.latest[1] >= self.periodic_from:
            self.pub.publish(self._answer(self.latest[0], self.latest[2]))

    def _answer(self, stamp, u: float, malformed: bool = False):
        if self.kind == "multi":
            return Float64MultiArray(data=[] if malformed else [u])
        if self.kind == "stamped":
            msg = JointState(name=["u"] if malformed else ["u_desired"], position=[u])
            msg.header.stamp = stamp
            return msg
        return Float64(data=u)


class Intruder(Node):
    def __init__(self):
        # a squatter offers no parameter services: it attacks the topics, not the filter's θ service
        squat = any(a == "kind:=squatter" for a in sys.argv)
        super().__init__("intruder", start_parameter_services=not squat)
        p = lambda n, d: self.declare_parameter(n, d).value  # noqa: E731
        self.kind = p("kind", "u_applied")
        self.at_sample = p("at_sample", 20)
        self.duration_s = p("duration_s", 1.0)
        self.value = p("value", 0.0)
        self.log_path = p("log", "")
        self.from_start = p("from_start", False)
        self.sent = 0
        self.first_sample = self.last_sample = None     # the plant's samples during the injection
        self.current = None
        self.started_at = None
        self.done = False
        self.rate_hz = p("rate_hz", 50.0)
        self.current_copy = None          # flood: the latest real measurement
        if self.kind != "flood":
            self.create_subscription(JointState, "measurement", self._on_measurement, LATCHED)
        if self.kind == "flood":
            # the plant's measurements only: a plain subscription here would wake this process at
            # each of its own copies (2 kHz of executor wake-ups: load no real flooder carries)
            self.sub = PinnedSubscription(self, JointState, "measurement", LATCHED,
                                          self._on_plant_measurement,
                                          allowed_node=peer_name(self, "perfusion_sim"))
            self.pub = self.create_publisher(JointState, "measurement", LATCHED)
            self.pub_u = self.create_publisher(Float64, "u_desired", RELIABLE)
        elif self.kind == "oversized":
            self.pub = self.create_publisher(JointState, "measurement", LATCHED)
            self.pub_status = self.create_publisher(DiagnosticStatus, "safety_filter/status", LATCHED)
            self.oversized = _oversized_messages()     # ~7 s to build: before the fault's sample
        elif self.kind == "u_applied":
            self.pub = self.create_publisher(JointState, "u_applied", RELIABLE)
        elif self.kind == "u_desired":
            self.pub = self.create_publisher(Float64, "u_desired", RELIABLE)
        elif self.kind == "u_applied_float64":
            self.pub = self.create_publisher(Float64, "u_applied", RELIABLE)
        elif self.kind.startswith("measurement"):
            self.pub = self.create_publisher(JointState, "measurement", LATCHED)
        elif self.kind == "tick":
            self.pub = self.create_publisher(JointState, "scenario/tick", RELIABLE)
        elif self.kind == "squatter":
            self.pub = self.create_publisher(JointState, "u_applied", RELIABLE)
            self.pub_status = self.create_publisher(DiagnosticStatus, "~/status", READER)
            self.answered = -1
            self.get_logger().warn(f"squatting as {self.get_fully_qualified_name()}: answering "
                                   f"every measurement with u = {self.value}")
        elif self.kind == "theta":
            self.client = AsyncParameterClient(self, "safety_filter")
            self.answers = []
        else:
            raise SystemExit(f"intruder: unknown kind {self.kind!r}")
        self.create_timer(1.0 / min(self.rate_hz, FLOOD_TIMER_HZ) if self.kind == "flood"
                          else 1.0 / self.rate_hz, self._send)

    def _on_plant_measurement(self, msg, info=None):
        self._on_measurement(msg)
        if self.current is not None and self.current[0]["sample"] >= self.at_sample - 1:
            self.current_copy = msg      # what the flood sends: a well-formed copy

    def _on_measurement(self, msg):
        if split_frame(msg.header.frame_id)[0] != "perfusion_reactor" or \
                len(msg.name) != len(msg.position):
            return                          # our own injected copies
        try:
            m = from_joint_state(msg)
        except MeasurementError:
            return
        if m["sample"] < 10**8:
            self.current = (m, msg)
        if self.kind == "squatter" and m["sample"] > self.answered:
            self._squat(m)

    def _squat(self, m):
        """The filter's answer to sample k as the filter writes it, without the key."""
        k = self.answered = m["sample"]
        self.first_sample = k if self.first_sample is None else self.first_sample
        self.last_sample = k
        self.pub_status.publish(status_msg.to_msg(
            self.get_fully_qualified_name(), DiagnosticStatus.OK, f"sample {k}: modified",
            {"sample": k, "u_d": self.value, "u_applied": self.value, "theta": 0.0,
             "modified": True, "certified": True, "fallback": "none"}))
        self.pub.publish(input_msg.to_joint_state(k, self.value, [self.value] * 2))
        self.sent += 1

    def _send(self):
        if self.kind == "squatter":
            return                          # answers measurements as they come (_squat)
        if self.done or (not self.from_start and (self.current is None or
                                                  self.current[0]["sample"] < self.at_sample)):
            return
        if self.started_at is None:
            self.started_at = time.monotonic()
            self.get_logger().warn(f"injecting {self.kind} from sample "
                                   f"{self.current[0]['sample'] if self.current else '- (before the run)'}")
        if time.monotonic() - self.started_at > self.duration_s and \
                (self.kind != "theta" or self.sent):      # theta: once its set went out
            self.done = True
            self._write_log()
            return
        if self.kind == "u_applied_float64":        # needs no measurement: up before the run
            self.pub.publish(Float64(data=self.value))
            if self.current is not None:
                self.first_sample = self.current[0]["sample"] if self.first_sample is None \
                    else self.first_sample
                self.last_sample = self.current[0]["sample"]
            self.sent += 1
            return
        m, raw = self.current
        if self.first_sample is None:
            self.first_sample = m["sample"]
        self.last_sample = m["sample"]
        if self.kind == "flood":
            self._flood()
            return
        if self.kind == "oversized":
            self._oversized(raw)
            return
        if self.kind == "u_applied":
            self.pub.publish(input_msg.to_joint_state(m["sample"], self.value, [self.value] * 2))
        elif self.kind == "u_desired":
            self.pub.publish(Float64(data=self.value))
        elif self.kind == "measurement_malformed":
            bad = JointState(name=list(raw.name), position=list(raw.position[:-3]))
            bad.header = raw.header
            self.pub.publish(bad)
        elif self.kind == "measurement_ahead":
            copy = JointState(name=list(raw.name), position=list(raw.position), header=raw.header)
            copy.header.frame_id = "perfusion_reactor"
            copy.position[0] = 1e9
            self.pub.publish(copy)
        elif self.kind == "tick":
            self.pub.publish(tick_msg.to_joint_state(10**9))
        elif self.kind == "theta":
            if self.sent == 0 and self.client.services_are_ready():
                fut = self.client.set_parameters([Parameter("theta", Parameter.Type.DOUBLE,
                                                            float(self.value))])
                fut.add_done_callback(lambda f: self.answers.append(
                    [r.successful for r in f.result().results]))
            else:
                return
        self.sent += 1

    def _flood(self):
        """Send what the rate owes since the start (a late timer catches up, in bursts of at most
        a tenth of a second's worth), one measurement copy and one u_desired each."""
        if self.current_copy is None:
            return
        owed = int((time.monotonic() - self.started_at) * self.rate_hz) - self.sent
        for _ in range(max(0, min(owed, int(self.rate_hz / 10) + 1))):
            self.pub.publish(self.current_copy)
            self.pub_u.publish(Float64(data=self.value))
            self.sent += 1

    def _oversized(self, raw):  # noqa: ARG002 - the messages are built at start
        """Once: an oversized JointState on measurement, then an oversized filter status."""
        if self.sent:
            self.done = True
            self._write_log()
            return
        joint_state, status = self.oversized
        self.pub.publish(joint_state)
        self.pub_status.publish(status)
        self.sent, self.oversized = 2, None

    def _write_log(self):
        if self.log_path:
            elapsed = None if self.started_at is None else time.monotonic() - self.started_at
            with open(self.log_path, "w") as fh:
                json.dump({"kind": self.kind, "sent": self.sent,
                           "first_sample": self.first_sample, "last_sample": self.last_sample,
                           "sent_per_s": round(self.sent / elapsed, 1) if elapsed else None,
                           "answers": getattr(self, "answers", None)}, fh)


def _oversized_messages() -> tuple[bytes, bytes]:
    """The CDR bytes of a JointState of OVERSIZED_ENTRIES names and positions (~20 MB) and of a
    DiagnosticStatus of ~OVERSIZED_STATUS_BYTES in key values."""
    from rclpy.serialization import serialize_message
    big = JointState(name=[f"j{i}" for i in range(OVERSIZED_ENTRIES)],
                     position=[0.5] * OVERSIZED_ENTRIES)
    big.header.frame_id = "perfusion_reactor"
    joint_state = serialize_message(big)
    del big
    per = 100
    status = serialize_message(DiagnosticStatus(
        level=DiagnosticStatus.OK, name="safety_filter: status", hardware_id="intruder",
        message="oversized", values=[KeyValue(key=f"k{i}", value="v" * per)
                                     for i in range(OVERSIZED_STATUS_BYTES // (per + 16))]))
    return joint_state, status


def main(argv=None) -> int:
    argv = list(sys.argv if argv is None else argv)
    if len(argv) < 2 or argv[1] not in ("controller", "intruder"):
        print("usage: python -m glyco_guard.faults controller|intruder --ros-args ...", file=sys.stderr)
        return 2
    cls = FaultyController if argv[1] == "controller" else Intruder
    rclpy.init(args=argv)
    node = None
    try:
        node = cls()
        rclpy.spin(node, TakeExecutor())     # as the real nodes spin (glyco_ros.ros_main)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            if isinstance(node, Intruder) and not node.done:
                node._write_log()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
