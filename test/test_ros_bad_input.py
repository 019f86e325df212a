"""Bad input over the wire: every rejection has a reason, is counted, and the output stays in bounds.

Real node processes on their own ROS_DOMAIN_ID; this test process plays the rest of the graph.
"""
import json
import math

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from glyco_ros import input_msg
from glyco_ros.measurement_msg import MeasurementError, from_joint_state, to_joint_state
from perfusion_sim.simulator import PerfusionSimulator, UncertaintyConfig
from ros_fixtures import domain, ros_context, start, wait_until

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATUS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.TRANSIENT_LOCAL)
NS = "/t"


class Probe(Node):
    """Collects statuses, u_applied, measurements and the latest diagnostics of one node."""

    def __init__(self, ctx):
        super().__init__("probe", namespace=NS, context=ctx)
        self.statuses, self.u_applied, self.measurements, self.diag = {}, [], [], {}
        self.create_subscription(DiagnosticStatus, "safety_filter/status", self._status, STATUS)
        self.create_subscription(DiagnosticStatus, "margin_adaptor/status", self._adaptor, STATUS)
        self.create_subscription(JointState, "u_applied",
                                 lambda m: self.u_applied.append(input_msg.from_joint_state(m)), 50)
        self.create_subscription(JointState, "measurement", self._measurement, LATCHED)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._diag, 50)
        self.adaptor = {}

    def _measurement(self, msg):
        try:
            self.measurements.append(from_joint_state(msg))
        except MeasurementError:
            pass                     # the test's own malformed copies

    def _status(self, msg):
        v = {kv.key: kv.value for kv in msg.values}
        self.statuses[int(v["sample"])] = v

    def _adaptor(self, msg):
        v = {kv.key: kv.value for kv in msg.values}
        self.adaptor[int(v["sample"])] = v

    def _diag(self, msg):
        for st in msg.status:
            self.diag[st.name.split(":")[0]] = {kv.key: kv.value for kv in st.values}


@pytest.fixture(scope="module")
def plant_measurements():
    sim = PerfusionSimulator(uncertainty=UncertaintyConfig().noise_free(), u_initial=0.857)
    return [sim.measure()] + [sim.step(0.857) for _ in range(12)]


def _settle(ex, seconds=2.0):
    """Discovery is asymmetric: our writer can see the node's reader before that reader has matched
    our writer, and a volatile message sent in between is lost. Give the other side time to match."""
    wait_until(lambda: False, seconds, spin=ex)


def peer(ctx, name):
    """A node of this test process under the name a graph node trusts for its input."""
    return Node(name, namespace=NS, context=ctx)


def _ros_args(*params):
    args = ["--ros-args", "-r", f"__ns:={NS}"]
    for p in params:
        args += ["-p", p]
    return args


def test_filter_rejects_bad_inputs_and_rogue_theta(tmp_path, plant_measurements):
    with domain() as did, ros_context(did) as (ctx, ex):
        node = start(["-m", "safety_filter_node.node", *_ros_args(
            "stale_timeout_s:=1.0", "wait_for_adaptor:=false")], did, tmp_path, "filter")
        try:
            probe, plant, controller, adaptor = Probe(ctx), peer(ctx, "perfusion_sim"), \
                peer(ctx, "controller"), peer(ctx, "margin_adaptor")
            for n in (probe, plant, controller, adaptor):
                ex.add_node(n)
            pub_m = plant.create_publisher(JointState, "measurement", LATCHED)
            pub_u = controller.create_publisher(Float64, "u_desired", 50)
            assert wait_until(lambda: pub_m.get_subscription_count() and pub_u.get_subscription_count(),
                              60, spin=ex), node.log_text()
            _settle(ex)

            def sample(k, u_d, x_nan=False):
                m = plant_measurements[k]
                msg = to_joint_state(m, 1.0)
                if x_nan:
                    msg.position[msg.name.index("x.Glc")] = math.nan
                pub_m.publish(msg)
                if u_d is not None:
                    pub_u.publish(Float64(data=u_d))
                assert wait_until(lambda: k in probe.statuses, 30, spin=ex), node.log_text()
                return probe.statuses[k]

            ok = sample(0, 0.85)
            assert ok["fallback"] == "none" and ok["certified"] == "True"
            cases = {1: (math.nan, False), 2: (math.inf, False), 3: (1.5, False), 4: (-0.2, False),
                     5: (0.85, True)}
            for k, (u_d, x_nan) in cases.items():
                st = sample(k, u_d, x_nan)
                assert st["fallback"] != "none", (k, st)
                assert json.loads(st["input_flags"]), (k, st)
                assert 0.0 <= float(st["u_applied"]) <= 1.0
            stale = sample(6, None)                     # no u_desired at all: watchdog fallback
            assert stale["fallback"] != "none"
            recovered = sample(7, 0.86)                 # the next good sample starts clean
            assert recovered["fallback"] == "none" and recovered["certified"] == "True"
            assert wait_until(lambda: len(probe.u_applied) == 8, 10, spin=ex), probe.u_applied
            # every answer names its sample, is in bounds and carries only in-bound plan inputs
            assert [k for k, _, _ in probe.u_applied] == list(range(8))
            assert all(0.0 <= u <= 1.0 and all(0.0 <= v <= 1.0 for v in plan)
                       for _, u, plan in probe.u_applied)

            # the same bad values again, now from the adaptor (the one node allowed to set theta)
            client = AsyncParameterClient(adaptor, f"{NS}/safety_filter")
            assert client.wait_for_services(timeout_sec=10)
            rogue = [Parameter("theta", Parameter.Type.DOUBLE, math.nan),
                     Parameter("theta", Parameter.Type.DOUBLE, -0.1),
                     Parameter("theta", Parameter.Type.DOUBLE, 0.5),
                     Parameter("theta", Parameter.Type.INTEGER, 1),
                     Parameter("theta", Parameter.Type.STRING, "x")]
            for p in rogue:
                fut = client.set_parameters([p])
                assert wait_until(fut.done, 10, spin=ex)
                res = fut.result().results[0]
                assert not res.successful and "theta" in res.reason, (p.value, res.reason)
            # a valid theta from any other node is refused, naming the caller
            foreign = AsyncParameterClient(probe, f"{NS}/safety_filter")
            assert foreign.wait_for_services(timeout_sec=10)
            fut = foreign.set_parameters([Parameter("theta", Parameter.Type.DOUBLE, 0.1)])
            assert wait_until(fut.done, 10, spin=ex)
            res = fut.result().results[0]
            assert not res.successful and f"{NS}/probe" in res.reason, res.reason
            fut = client.set_parameters([Parameter("theta", Parameter.Type.DOUBLE, 0.05)])
            assert wait_until(fut.done, 10, spin=ex) and fut.result().results[0].successful
            assert wait_until(lambda: probe.diag.get("safety_filter", {}).get("theta_rejections") == "6"
                              and probe.diag["safety_filter"].get("rejected_inputs") == "5"
                              and probe.diag["safety_filter"].get("stale") == "1"
                              and f"{NS}/probe" in probe.diag["safety_filter"].get(
                                  "theta_foreign_setters", ""), 10, spin=ex), probe.diag
            after = sample(8, 0.85)
            assert float(after["theta"]) == 0.05
        finally:
            node.stop()


def test_filter_rejects_a_measurement_far_ahead_and_measurements_from_others(tmp_path,
                                                                          plant_measurements):
    with domain() as did, ros_context(did) as (ctx, ex):
        node = start(["-m", "safety_filter_node.node", *_ros_args(
            "stale_timeout_s:=0.5", "wait_for_adaptor:=false")], did, tmp_path, "filter")
        try:
            probe, plant, controller = Probe(ctx), peer(ctx, "perfusion_sim"), peer(ctx, "controller")
            for n in (probe, plant, controller):
                ex.add_node(n)
            pub_m = plant.create_publisher(JointState, "measurement", LATCHED)
            pub_other = probe.create_publisher(JointState, "measurement", LATCHED)
            pub_u = controller.create_publisher(Float64, "u_desired", 50)
            assert wait_until(lambda: pub_m.get_subscription_count() and pub_u.get_subscription_count()
                              and pub_other.get_subscription_count(), 60, spin=ex), node.log_text()
            _settle(ex)
            pub_m.publish(to_joint_state(plant_measurements[0], 1.0))
            pub_u.publish(Float64(data=0.85))
            assert wait_until(lambda: 0 in probe.statuses, 30, spin=ex), node.log_text()
            ahead = to_joint_state(plant_measurements[1], 1.0)
            ahead.position[0] = 1e9                      # one stray index, from the plant's name
            pub_m.publish(ahead)
            pub_other.publish(to_joint_state(plant_measurements[1], 1.0))   # from another node
            bad = to_joint_state(plant_measurements[1], 1.0)
            bad.position = list(bad.position[:-2])        # lengths differ
            pub_m.publish(bad)
            wait_until(lambda: False, 1.5, spin=ex)
            assert set(probe.statuses) == {0}, sorted(probe.statuses)
            for k in (1, 2):                              # the real plant goes on: answered
                pub_m.publish(to_joint_state(plant_measurements[k], 1.0))
                pub_u.publish(Float64(data=0.85))
                assert wait_until(lambda: k in probe.statuses, 30, spin=ex), node.log_text()
            assert probe.statuses[2]["fallback"] == "none"
            assert wait_until(lambda: f"{NS}/probe" in probe.diag.get("safety_filter", {}).get(
                "foreign_publishers", ""), 10, spin=ex), probe.diag
        finally:
            node.stop()


def test_plant_applies_only_the_filters_answer_to_the_current_sample(tmp_path):
    with domain() as did, ros_context(did) as (ctx, ex):
        node = start(["-m", "perfusion_sim.node", *_ros_args(
            "autostart:=true", "step_timeout_s:=2.0", "uncertainty.state_noise:=0.0",
            "uncertainty.pg0_noise:=0.0", "uncertainty.input_delay_max_min:=0.0")],
            did, tmp_path, "plant")
        try:
            probe, filt = Probe(ctx), peer(ctx, "safety_filter")
            ex.add_node(probe)
            ex.add_node(filt)
            pub = filt.create_publisher(JointState, "u_applied", 10)
            rogue = probe.create_publisher(JointState, "u_applied", 10)
            assert wait_until(lambda: probe.measurements and pub.get_subscription_count()
                              and rogue.get_subscription_count(), 60, spin=ex), node.log_text()
            by_sample = lambda: {m["sample"]: m for m in probe.measurements}  # noqa: E731 (latched repeats)
            send = lambda k, u, plan=(): pub.publish(input_msg.to_joint_state(k, u, plan))  # noqa: E731
            # handshake: answer the current sample until the plant applies an answer (the plant
            # steps on its 2 s deadline meanwhile, so the sample it waits on moves)
            newest = lambda: max(by_sample())  # noqa: E731
            while not any(m["input_source"] == 0 for m in by_sample().values()):
                send(newest(), 0.857, [0.95, 0.97])
                wait_until(lambda: False, 0.2, spin=ex)
            k = newest()
            # sample k: garbage first (bad values, wrong samples, a foreign sender), then the answer
            for j, u in [(k, math.nan), (k, 1.7), (k, -math.inf), (k - 1, 0.5), (k + 4, 0.5)]:
                send(j, u)
            rogue.publish(input_msg.to_joint_state(k, 0.0))
            send(k, 0.9, [0.91, 0.92])
            send(k, 0.2)                                   # a duplicate: not applied
            assert wait_until(lambda: k + 1 in by_sample(), 10, spin=ex), node.log_text()
            assert by_sample()[k + 1]["u_applied"] == 0.9 and by_sample()[k + 1]["input_source"] == 0
            # samples k+1, k+2, k+3 get no answer: the plan certified at k, then the safe input
            assert wait_until(lambda: k + 4 in by_sample(), 20, spin=ex), node.log_text()
            got = [(by_sample()[j]["u_applied"], by_sample()[j]["input_source"])
                   for j in (k + 2, k + 3, k + 4)]
            assert got == [(0.91, 1), (0.92, 1), (1.0, 3)], got
            assert wait_until(lambda: probe.diag.get("perfusion_sim", {}).get("rejected_invalid") == "3"
                              # late: the answer to k-1, and the second answer to k (the plant
                              # stepped on the first at once: a duplicate then names a past sample)
                              and int(probe.diag["perfusion_sim"].get("rejected_late")) >= 2
                              and int(probe.diag["perfusion_sim"].get("rejected_ahead")) >= 1
                              and f"{NS}/probe" in probe.diag["perfusion_sim"].get("foreign_publishers", "")
                              and int(probe.diag["perfusion_sim"].get("missed_steps")) >= 3, 10, spin=ex), \
                json.dumps(probe.diag.get("perfusion_sim"))
        finally:
            node.stop()


def test_adaptor_does_not_average_a_nan_measurement(tmp_path, plant_measurements):
    with domain() as did, ros_context(did) as (ctx, ex):
        node = start(["-m", "margin_adaptor_node.node", *_ros_args()], did, tmp_path, "adaptor")
        try:
            probe, plant, filt = Probe(ctx), peer(ctx, "perfusion_sim"), peer(ctx, "safety_filter")
            for n in (probe, plant, filt):
                ex.add_node(n)
            pub_m = plant.create_publisher(JointState, "measurement", LATCHED)
            pub_s = filt.create_publisher(DiagnosticStatus, "safety_filter/status", STATUS)
            assert wait_until(lambda: pub_m.get_subscription_count() and pub_s.get_subscription_count(),
                              60, spin=ex), node.log_text()
            _settle(ex)
            for k in range(3):
                msg = to_joint_state(plant_measurements[k], 1.0)
                if k == 2:
                    msg.position[msg.name.index("q_glc")] = math.nan
                pub_m.publish(msg)
                assert wait_until(lambda: k in probe.adaptor, 30, spin=ex), node.log_text()
                st = DiagnosticStatus(name="filter")
                from diagnostic_msgs.msg import KeyValue
                st.values = [KeyValue(key="sample", value=str(k)),
                             KeyValue(key="theta", value=probe.adaptor[k]["theta"])]
                pub_s.publish(st)
            counts = json.loads(probe.adaptor[2]["counts"])
            assert counts["samples"] == 2 and counts["rejected_cost"] == 1 and counts["accepted"] == 1
            assert np.isfinite(float(probe.adaptor[2]["theta"]))
        finally:
            node.stop()
