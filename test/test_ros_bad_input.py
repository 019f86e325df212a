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

from perfusion_sim.measurement_msg import from_joint_state, to_joint_state
from perfusion_sim.simulator import PerfusionSimulator, UncertaintyConfig
from ros_fixtures import domain, ros_context, start, wait_until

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
        self.create_subscription(Float64, "u_applied", lambda m: self.u_applied.append(m.data), 50)
        self.create_subscription(JointState, "measurement",
                                 lambda m: self.measurements.append(from_joint_state(m)), LATCHED)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._diag, 50)
        self.adaptor = {}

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
            probe = Probe(ctx)
            ex.add_node(probe)
            pub_m = probe.create_publisher(JointState, "measurement", LATCHED)
            pub_u = probe.create_publisher(Float64, "u_desired", 50)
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
            assert all(0.0 <= u <= 1.0 and math.isfinite(u) for u in probe.u_applied)
            assert wait_until(lambda: len(probe.u_applied) == 8, 10, spin=ex), probe.u_applied

            client = AsyncParameterClient(probe, f"{NS}/safety_filter")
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
            fut = client.set_parameters([Parameter("theta", Parameter.Type.DOUBLE, 0.05)])
            assert wait_until(fut.done, 10, spin=ex) and fut.result().results[0].successful
            assert wait_until(lambda: probe.diag.get("safety_filter", {}).get("theta_rejections") == "5"
                              and probe.diag["safety_filter"].get("rejected_inputs") == "5"
                              and probe.diag["safety_filter"].get("stale") == "1", 10, spin=ex), \
                probe.diag
            after = sample(8, 0.85)
            assert float(after["theta"]) == 0.05
        finally:
            node.stop()


def test_plant_rejects_bad_u_applied_and_holds_bounds(tmp_path):
    with domain() as did, ros_context(did) as (ctx, ex):
        node = start(["-m", "perfusion_sim.node", *_ros_args(
            "autostart:=true", "step_timeout_s:=30.0", "uncertainty.state_noise:=0.0",
            "uncertainty.pg0_noise:=0.0", "uncertainty.input_delay_max_min:=0.0")], did, tmp_path, "plant")
        try:
            probe = Probe(ctx)
            ex.add_node(probe)
            pub = probe.create_publisher(Float64, "u_applied", 10)
            assert wait_until(lambda: probe.measurements and pub.get_subscription_count(), 60, spin=ex), \
                node.log_text()
            by_sample = lambda: {m["sample"]: m for m in probe.measurements}  # noqa: E731 (latched repeats)
            # handshake: repeat a valid input until the plant steps, so the link is known to be up
            while 1 not in by_sample():
                pub.publish(Float64(data=0.857))
                assert wait_until(lambda: 1 in by_sample(), 1.0, spin=ex) or len(probe.measurements) < 50
            for i, u in enumerate([math.nan, 1.7, -math.inf, 0.9], start=2):
                pub.publish(Float64(data=u))
                assert wait_until(lambda: i in by_sample(), 30, spin=ex), node.log_text()
            applied = [by_sample()[i]["u_applied"] for i in range(2, 6)]
            assert applied == [0.857, 0.857, 0.857, 0.9]      # hold on each rejected input, then 0.9
            assert wait_until(lambda: probe.diag.get("perfusion_sim", {}).get("rejected_inputs") == "3"
                              and probe.diag["perfusion_sim"].get("missed_steps") == "3", 10, spin=ex)
        finally:
            node.stop()


def test_adaptor_does_not_average_a_nan_measurement(tmp_path, plant_measurements):
    with domain() as did, ros_context(did) as (ctx, ex):
        node = start(["-m", "margin_adaptor_node.node", *_ros_args()], did, tmp_path, "adaptor")
        try:
            probe = Probe(ctx)
            ex.add_node(probe)
            pub_m = probe.create_publisher(JointState, "measurement", LATCHED)
            pub_s = probe.create_publisher(DiagnosticStatus, "safety_filter/status", STATUS)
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
