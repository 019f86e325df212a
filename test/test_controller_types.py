"""A controller as it comes, over real DDS (issue #25 items 3-4): on a timer or event-driven, its
u_desired as Float64, Float64MultiArray or stamped JointState; staleness counted and never silent;
real time starts clean."""
from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from ros_fixtures import run_cli

pytestmark = pytest.mark.ros   # starts ROS 2 processes

# A controller written as users write them: it reads the measurement (sample, p_g0 by name), logs
# each answer, and publishes either once per measurement or its latest answer on a steady 20 ms
# timer (the way many ROS controllers publish commands), as Float64, Float64MultiArray or a
# JointState stamped with the measurement's header.stamp.
CONTROLLER = '''
import sys
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

KIND, PERIOD = remove_ros_args(sys.argv)[1], float(remove_ros_args(sys.argv)[2])


class Ctl(Node):
    def __init__(self):
        super().__init__("controller")
        msg_type = {"float": Float64, "multi": Float64MultiArray, "stamped": JointState}[KIND]
        self.pub = self.create_publisher(msg_type, "u_desired", 10)
        self.latest = None
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(JointState, "measurement", self.on_measurement, qos)
        if PERIOD > 0:
            self.create_timer(PERIOD, self.publish, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def on_measurement(self, m):
        v = dict(zip(m.name, m.position))
        k = int(v["sample"])
        u = min(1.0, max(0.0, 0.857 + 0.05 * (35.0 - v["p_g0"]) + 0.001 * (k % 7)))
        self.latest = (m.header.stamp, u)
        print(f"answer sample={k} u={u!r}", flush=True)
        if PERIOD <= 0:
            self.publish()

    def publish(self):
        if self.latest is None:
            return
        stamp, u = self.latest
        if KIND == "float":
            self.pub.publish(Float64(data=u))
        elif KIND == "multi":
            self.pub.publish(Float64MultiArray(data=[u]))
        else:
            msg = JointState(name=["u_desired"], position=[u])
            msg.header.stamp = stamp
            self.pub.publish(msg)


rclpy.init()
node = Ctl()
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
finally:
    node.destroy_node()
    rclpy.try_shutdown()
'''

TYPES = {"float": "Float64", "multi": "Float64MultiArray", "stamped": "JointState"}


def _run(tmp_path: Path, kind: str, period: float, *args: str, samples: int = 60) -> dict:
    script = tmp_path / "ctl.py"
    script.write_text(CONTROLLER)
    out = tmp_path / "run"
    return run_cli(out, "--scenario", "smoke", "--samples", str(samples),
                   "--controller-cmd", f"{sys.executable} {script} {kind} {period}",
                   "--controller-type", TYPES[kind], *args)


def _followed(out: Path) -> tuple[float, int]:
    """Fraction of the filter's samples whose u_desired is the controller's own answer to that
    sample (from the controller's log), and the number of samples compared."""
    answers = {int(k): float(u) for k, u in
               re.findall(r"answer sample=(\d+) u=([0-9.e+-]+)", (out / "logs" / "controller.log").read_text())}
    used = {}
    for line in (out / "samples.jsonl").open():
        d = json.loads(line)
        if "filter" in d:
            used[d["filter"]] = d["u_d"]
    same = sum(1 for k, u in used.items() if u is not None and answers.get(k) == u)
    return same / max(1, len(used)), len(used)


def _bag_status_flags(out: Path) -> list[str]:
    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([out / "bag"], default_typestore=store) as reader:
        conns = [c for c in reader.connections if c.topic == "/perfusion/safety_filter/status"]
        return [{kv.key: kv.value for kv in reader.deserialize(raw, c.msgtype).values}
                .get("answer_arrived_before_measurement") for c, _t, raw in reader.messages(conns)]


def test_stamped_answers_of_a_periodic_controller_pair_exactly(tmp_path):
    s = _run(tmp_path, "stamped", 0.02)
    c = s["controller"]
    assert s["status"] == "ok", (s["warnings"], s["errors"])
    assert c["type"] == "sensor_msgs/msg/JointState" and c["node"] == "/perfusion/controller"
    assert c["stale_answers"] == 0 and c["samples_without_answer"] == 0, c
    assert c["answers_per_sample"] > 1.0, c          # a timer repeats its answer: counted, not used
    followed, n = _followed(tmp_path / "run")
    assert followed == 1.0 and n == 61, (followed, n)
    flags = _bag_status_flags(tmp_path / "run")
    assert len(flags) == 61 and set(flags) <= {"True", "False"}


def test_an_unstamped_periodic_controller_is_reported_stale_with_the_remedy(tmp_path):
    # 5 ms: its answer to k-1 is sent between the filter's decision and measurement k nearly every
    # sample (at 20 ms about 1 in 20: too few to count on in 60 samples)
    s = _run(tmp_path, "float", 0.005)
    c = s["controller"]
    assert c["type"] == "std_msgs/msg/Float64" and c["stale_answers"] > 0, c
    assert s["status"] == "degraded"
    assert any("sent before the measurement" in w and "stamp your answers (--controller-type JointState)"
               in w for w in s["warnings"]), \
        s["warnings"]
    flags = _bag_status_flags(tmp_path / "run")
    # the record says it per sample; the count is over the samples the plant stepped (the filter's
    # answer to the last measurement, sample 60, is applied by no step)
    assert flags[:-1].count("True") == c["stale_answers"], (flags, c)
    assert s["uncertified_applied"] == 0 and s["bound_violations"] == 0


def test_a_settle_window_follows_an_unstamped_periodic_controller(tmp_path):
    s = _run(tmp_path, "float", 0.02, "--answer-settle", "0.06", "--no-record")
    c = s["controller"]
    assert c["answer_settle_s"] == 0.06 and c["stale_answers"] == 0, c
    followed, n = _followed(tmp_path / "run")
    assert followed >= 0.95 and n == 61, followed      # 3 timer periods: the newest is k's answer
    assert s["uncertified_applied"] == 0


def test_float64_multiarray_drives_the_plant_and_is_recorded_as_such(tmp_path):
    s = _run(tmp_path, "multi", 0.0)
    assert s["status"] == "ok", (s["warnings"], s["errors"])
    assert s["controller"]["stale_answers"] == 0 and s["controller"]["answers"] == 61, s["controller"]
    followed, _n = _followed(tmp_path / "run")
    assert followed == 1.0
    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([tmp_path / "run" / "bag"], default_typestore=store) as reader:
        conns = [c for c in reader.connections if c.topic == "/perfusion/u_desired"]
        assert [c.msgtype for c in conns] == ["std_msgs/msg/Float64MultiArray"]
        data = [list(reader.deserialize(raw, c.msgtype).data) for c, _t, raw in reader.messages(conns)]
    assert len(data) == 61 and all(len(d) == 1 and 0.0 <= d[0] <= 1.0 for d in data)


def test_realtime_with_our_controller_starts_clean_and_answers_k_with_k(tmp_path):
    """No fallback at sample 0 before the first answer, and each sample is decided on the
    controller's answer to it (before: on the one to k-1, 59 of 60)."""
    s = run_cli(tmp_path, "--scenario", "smoke", "--mode", "realtime", "--time-scale", "0.001",
                "--samples", "60")
    assert s["status"] == "ok", (s["warnings"], s["errors"])
    assert s["filter_fallbacks"] == 0 and s["fallbacks"] == 0
    assert s["controller"]["stale_answers"] == 0 and s["controller"]["samples_without_answer"] == 0
    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([tmp_path / "bag"], default_typestore=store) as reader:
        conns = [c for c in reader.connections if c.topic == "/perfusion/u_desired"]
        answers = [reader.deserialize(raw, c.msgtype).data for c, _t, raw in reader.messages(conns)]
    used = {}
    for line in (tmp_path / "samples.jsonl").open():
        d = json.loads(line)
        if "filter" in d:
            used[d["filter"]] = d["u_d"]
    # our controller answers each p_g0 once, in order: its k-th answer is its answer to k
    assert all(u is not None and math.isfinite(u) for u in used.values())
    assert sum(1 for k, u in used.items() if k < len(answers) and answers[k] == u) == len(used), \
        (len(used), len(answers))


@pytest.mark.parametrize("settle", [None, "0.05"])
def test_realtime_unstamped_periodic_is_said_without_settle_and_followed_with_it(tmp_path, settle):
    """In real time an unstamped timer's first answer after measurement k is often its answer to
    k-1 (seen: followed 0.38 with stale_answers 0): what the filter can observe, answers per
    sample, is said with the remedy; with --answer-settle the newest answer is k's."""
    s = _run(tmp_path, "float", 0.02, "--mode", "realtime", "--time-scale", "0.001", "--no-record",
             *(["--answer-settle", settle] if settle else []), samples=30)
    c = s["controller"]
    assert c["answers_per_sample"] > 2, c
    warned = [w for w in s["warnings"] if "unstamped answers per sample" in w]
    followed, n = _followed(tmp_path / "run")
    if settle is None:
        assert s["status"] == "degraded" and warned and "--answer-settle S" in warned[0], s["warnings"]
    else:
        assert s["status"] == "ok" and not warned, (s["warnings"], s["errors"])
        assert followed >= 0.95 and n == 31, followed
