"""The plant over real DDS with the run's key: an authentic answer from another run (another key)
and a replayed earlier answer of the filter are rejected and named; the filter's answer is applied.

The plant is a real process given the key file as `glyco-guard run` gives it ($GLYCO_GUARD_KEY_FILE);
this test process plays the filter (signing under that key) and the intruders.
"""
import json

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from glyco_ros import input_msg
from glyco_ros.measurement_msg import MeasurementError, from_joint_state
from glyco_ros.message_auth import Signer, Verifier, read_key_file, write_key_file
from ros_fixtures import domain, ros_context, start, wait_until

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
NS = "/t"


class Probe(Node):
    def __init__(self, ctx, key):
        super().__init__("probe", namespace=NS, context=ctx)
        self.raw, self.diag = [], {}
        self.create_subscription(JointState, "measurement", self.raw.append, LATCHED)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._diag, 50)
        self.verify = Verifier(key, f"{NS}/perfusion_sim", f"{NS}/measurement")

    def by_sample(self):
        out = {}
        for msg in self.raw:
            try:
                out[from_joint_state(msg)["sample"]] = (from_joint_state(msg), msg)
            except MeasurementError:
                pass
        return out

    def _diag(self, msg):
        for st in msg.status:
            self.diag[st.name.split(":")[0]] = {kv.key: kv.value for kv in st.values}


def test_plant_rejects_another_runs_answer_and_a_replay(tmp_path):
    key_file = write_key_file(tmp_path / "run.key")
    key, other_run = read_key_file(key_file), b"\x01" * 32
    with domain() as did, ros_context(did) as (ctx, ex):
        node = start(["-m", "perfusion_sim.node", "--ros-args", "-r", f"__ns:={NS}", "-p",
                      "autostart:=true", "-p", "step_timeout_s:=2.0"], did, tmp_path, "plant",
                     GLYCO_GUARD_KEY_FILE=str(key_file))
        try:
            probe = Probe(ctx, key)
            filt = Node("safety_filter", namespace=NS, context=ctx)
            other = Node("safety_filter", namespace=NS, context=ctx)   # another run's filter
            for n in (probe, filt, other):
                ex.add_node(n)
            pub, pub_other = (n.create_publisher(JointState, "u_applied", 10) for n in (filt, other))
            ours = Signer(key, f"{NS}/safety_filter", f"{NS}/u_applied")
            theirs = Signer(other_run, f"{NS}/safety_filter", f"{NS}/u_applied")
            assert wait_until(lambda: probe.raw and pub.get_subscription_count()
                              and pub_other.get_subscription_count(), 60, spin=ex), node.log_text()
            newest = lambda: max(probe.by_sample())  # noqa: E731
            sent = []
            while not any(m["input_source"] == 0 for m, _ in probe.by_sample().values()):
                sent.append(ours.sign(input_msg.to_joint_state(newest(), 0.857, [0.95, 0.97])))
                pub.publish(sent[-1])
                wait_until(lambda: False, 0.2, spin=ex)
            k = newest()
            # the measurement is signed by the plant under the same key
            assert probe.verify.check(probe.by_sample()[k][1]).ok
            pub_other.publish(theirs.sign(input_msg.to_joint_state(k, 0.0, [0.0, 0.0])))
            pub.publish(sent[0])                                  # an earlier authentic answer again
            wait_until(lambda: False, 0.5, spin=ex)
            assert k + 1 not in probe.by_sample(), "stepped on a rejected answer"
            pub.publish(ours.sign(input_msg.to_joint_state(k, 0.9, [0.91, 0.92])))
            assert wait_until(lambda: k + 1 in probe.by_sample(), 10, spin=ex), node.log_text()
            applied = probe.by_sample()[k + 1][0]
            assert (applied["u_applied"], applied["input_source"]) == (0.9, 0)

            def named():
                d = probe.diag.get("perfusion_sim", {})
                who = d.get("foreign_publishers", "")
                return int(d.get("rejected_unauthenticated", 0)) >= 2 and "bad MAC" in who \
                    and "replay" in who and d.get("auth") == "on"
            assert wait_until(named, 10, spin=ex), json.dumps(probe.diag.get("perfusion_sim"))
        finally:
            node.stop()


def test_a_node_without_a_key_refuses_to_start_naming_the_remedy(tmp_path):
    with domain() as did:
        node = start(["-m", "perfusion_sim.node"], did, tmp_path, "plant", GLYCO_GUARD_AUTH="")
        assert node.wait(60) == 1
        assert "GLYCO_GUARD_KEY_FILE" in node.log_text() and "GLYCO_GUARD_AUTH=off" in node.log_text()
        loose = write_key_file(tmp_path / "loose.key")
        loose.chmod(0o644)
        node = start(["-m", "perfusion_sim.node"], did, tmp_path, "plant2",
                     GLYCO_GUARD_KEY_FILE=str(loose))
        assert node.wait(60) == 1
        assert f"key file {loose}: mode 0644" in node.log_text(), node.log_text()[-1500:]
