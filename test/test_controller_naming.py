"""The controller is named by configuration (issue #25 items 1, 2, 5), over real processes and DDS.

A user's controller as a new user writes it (CONTROLLER below, written into tmp_path): node `my_pi`,
std_msgs/Float64 on `cmd`, one answer per p_g0, no sim time, knowing nothing of glyco_guard. Each
run is short (<= 40 samples); the exit codes are glyco_ros/exit_codes.py's.
"""
from __future__ import annotations

import json
import sys
import time

import pytest

from ros_fixtures import domain, ros_context, run_cli, start, wait_until

pytestmark = pytest.mark.ros

CONTROLLER = '''
import os, sys
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, Float64MultiArray

OPTS = dict(a.split("=", 1) if "=" in a else (a, "1") for a in sys.argv[1:] if not a.startswith("-"))
HERE = os.path.dirname(os.path.abspath(__file__))


class MyPI(Node):
    def __init__(self):
        sim = [Parameter("use_sim_time", value=True)] if "sim_time" in OPTS else []
        super().__init__("my_pi", parameter_overrides=sim)
        self.n, self.integral, self.u, self.fresh = 0, 0.0, None, False
        self.kind = Float64MultiArray if "wrong_type" in OPTS else Float64
        self.pub = self.create_publisher(self.kind, "cmd", 10)
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(Float64, "p_g0", self.on_p, qos)
        if "periodic" in OPTS:      # a periodic controller: its timer on sim time, every 20 ms
            self.create_timer(0.02, self.on_timer)

    def on_p(self, msg):
        self.n += 1
        marker = os.path.join(HERE, "crashed")
        if self.n == int(OPTS.get("crash_at", 0)) and not os.path.exists(marker):
            open(marker, "w").close()          # once: the respawned process answers on
            print(f"crash at answer {self.n}", flush=True)
            os._exit(3)
        error = 35.0 - msg.data
        self.integral += error
        self.u = min(1.0, max(0.0, 0.857 + 0.05 * error + 0.005 * self.integral))
        self.fresh = True
        if "periodic" not in OPTS:
            self.send()

    def on_timer(self):      # periodic: the answer to a new p_g0 goes out on the next tick
        print(f"timer t_ns={self.get_clock().now().nanoseconds}", flush=True)
        if self.fresh:
            self.send()

    def send(self):
        self.fresh = False
        self._send()

    def _send(self):
        self.pub.publish(Float64MultiArray(data=[self.u]) if self.kind is Float64MultiArray
                         else Float64(data=self.u))
        print(f"answer u={self.u!r}", flush=True)


def main():
    rclpy.init()
    node = MyPI()
    print(f"my_pi: {node.get_fully_qualified_name()} use_sim_time="
          f"{node.get_parameter('use_sim_time').value}", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


main()
'''


def _controller(tmp_path, *opts: str) -> str:
    script = tmp_path / "ctl" / "my_pi.py"
    script.parent.mkdir(exist_ok=True)
    script.write_text(CONTROLLER)
    return " ".join([sys.executable, str(script), *opts])


def _records(out, key: str) -> list[dict]:
    return [r for r in map(json.loads, (out / "samples.jsonl").read_text().splitlines()) if key in r]


def _answers(log_path) -> list[float]:
    return [float(ln.split("u=", 1)[1]) for ln in log_path.read_text().splitlines()
            if ln.startswith("answer u=")]


@pytest.mark.parametrize("name", ["my_pi", None])
def test_a_controller_under_any_name_drives_the_plant(tmp_path, name):
    """The README line (`--controller-cmd ... --controller-remap cmd:=u_desired`), with the child's
    own name trusted (`--controller-node my_pi`) or renamed to the default `controller`: the run
    says so, completes ok, and every sample's u_desired is the child's own answer. The child does
    not use sim time (never subscribes /clock) in a lockstep run: no hidden requirement."""
    out = tmp_path / "run"
    s = run_cli(out, "--scenario", "smoke", "--samples", "30", "--no-record",
                "--controller-cmd", _controller(tmp_path), "--controller-remap", "cmd:=u_desired",
                *(["--controller-node", name] if name else []))
    fqn = f"/perfusion/{name or 'controller'}"
    log = (out / "run.log").read_text()
    assert f"started as {fqn}, the node the filter trusts for u_desired" in log, log[-2000:]
    assert s["status"] == "ok" and s["samples"] == 30 and s["uncertified_applied"] == 0, s
    assert s["fallbacks"] == 0 and s["foreign_publishers"] == {}, s
    ctl = (out / "logs" / "controller.log").read_text()
    assert f"my_pi: {fqn} use_sim_time=False" in ctl, ctl[:500]
    u_d = [r["u_d"] for r in sorted(_records(out, "filter"), key=lambda r: r["filter"])]
    assert len(u_d) >= 30 and u_d == _answers(out / "logs" / "controller.log")[:len(u_d)]


def test_a_wrong_type_from_the_trusted_node_fails_at_once_naming_it(tmp_path):
    """Readiness names the cause it already knows, within seconds (not the 90 s wait): exit 2."""
    out = tmp_path / "run"
    t0 = time.monotonic()
    s = run_cli(out, "--scenario", "smoke", "--samples", "30", "--no-record", "--controller-node",
                "my_pi", "--controller-cmd", _controller(tmp_path, "wrong_type"),
                "--controller-remap", "cmd:=u_desired", expect_code=2)
    assert time.monotonic() - t0 < 45
    want = ("node /perfusion/my_pi publishes u_desired as std_msgs/msg/Float64MultiArray but the "
            "filter expects std_msgs/msg/Float64")
    assert s["status"] == "failed" and want in s["errors"][0]["reason"], s["errors"]
    assert want in (out / "run.log").read_text()


def test_a_forgotten_remap_is_named_with_the_topic_the_controller_publishes(tmp_path):
    """The trusted node is up but writes `cmd`, not u_desired: named with the remap to give, in
    seconds (NO_WRITER_GRACE_S after it joined), exit 2."""
    out = tmp_path / "run"
    t0 = time.monotonic()
    s = run_cli(out, "--scenario", "smoke", "--samples", "30", "--no-record", "--controller-node",
                "my_pi", "--controller-cmd", _controller(tmp_path), expect_code=2)
    assert time.monotonic() - t0 < 60
    reason = s["errors"][0]["reason"]
    assert "no writer of u_desired from /perfusion/my_pi: the node is in the graph but does not " \
        "publish /perfusion/u_desired" in reason, reason
    assert "/perfusion/cmd as std_msgs/msg/Float64" in reason and "--controller-remap cmd:=u_desired" \
        in reason, reason


def test_a_controller_started_separately_is_waited_for_by_its_configured_name(tmp_path):
    """`--nodes` without the controller and `--controller-node /perfusion/my_pi`: the run waits
    for that node (no key file needed: u_desired is pinned by name), which drives the plant."""
    out = tmp_path / "run"
    cmd = _controller(tmp_path).split()
    with domain() as did:
        ctl = start(cmd[1:] + ["--ros-args", "-r", "__ns:=/perfusion", "-r", "cmd:=u_desired"],
                    did, tmp_path, "my_pi")
        try:
            s = run_cli(out, "--scenario", "smoke", "--samples", "30", "--no-record", "--domain",
                        str(did), "--nodes", "perfusion_sim,safety_filter,margin_adaptor",
                        "--controller-node", "/perfusion/my_pi", extra_env={"ROS_DOMAIN_ID": str(did)})
        finally:
            ctl.stop()
    assert s["status"] == "ok" and s["samples"] == 30 and s["uncertified_applied"] == 0, s
    u_d = [r["u_d"] for r in sorted(_records(out, "filter"), key=lambda r: r["filter"])]
    assert len(u_d) >= 30 and u_d == _answers(tmp_path / "my_pi.log")[:len(u_d)]


def test_a_missing_separate_controller_is_named_with_how_to_start_it(tmp_path):
    out = tmp_path / "run"
    s = run_cli(out, "--scenario", "smoke", "--samples", "30", "--no-record", "--nodes",
                "perfusion_sim,safety_filter,margin_adaptor", "--controller-node", "my_pi",
                "--wait-remote", "3", expect_code=2)
    reason = s["errors"][0]["reason"]
    assert "not found after 3 s: /perfusion/my_pi" in reason, reason
    assert "-r __node:=my_pi -r __ns:=/perfusion" in reason and "firewall" not in reason, reason
    assert "glyco-guard serve --nodes controller" not in reason, reason   # serve cannot start it


def test_trust_on_first_use_re_pins_a_respawned_controller(tmp_path):
    """`--controller-node ''` and a child that crashes at its 10th answer: the supervisor
    respawns it, the filter re-pins the new process (new GID) and is back on its answers within
    3 samples; the run completes degraded (a restart is a named error): exit 1."""
    out = tmp_path / "run"
    s = run_cli(out, "--scenario", "smoke", "--samples", "40", "--no-record", "--controller-node", "",
                "--controller-cmd", _controller(tmp_path, "crash_at=10"),
                "--controller-remap", "cmd:=u_desired", expect_code=1)
    assert "trust on first use" in (out / "run.log").read_text()
    assert s["samples"] == 40 and s["uncertified_applied"] == 0 and s["restarts"] == {"controller": 1}, s
    assert s["status"] == "degraded" and s["foreign_publishers"] == {}, s
    rows = sorted(_records(out, "filter"), key=lambda r: r["filter"])
    fallback = [r["filter"] for r in rows if r["fallback"] != "none"]
    # none at all when the new process answers the latched measurement within the stale timeout
    assert len(fallback) <= 3 and all(k <= 9 + 3 for k in fallback), fallback
    assert all(r["fallback"] == "none" for r in rows if r["filter"] > 12)


def test_a_periodic_controller_on_sim_time_does_not_stall_the_loop(tmp_path):
    """Lockstep: a controller that sends its answer on a 20 ms timer on sim time. Its timer fires at
    the jump to t_k, before the new p_g0 is in; the next tick needs /clock to move while the plant
    waits (at wall rate from t_k, below t_k+1). A frozen clock left every sample to the filter's
    stale timeout and its fallback (issue #25)."""
    out = tmp_path / "run"
    s = run_cli(out, "--scenario", "smoke", "--samples", "20", "--no-record", "--controller-cmd",
                _controller(tmp_path, "periodic", "sim_time"), "--controller-remap", "cmd:=u_desired",
                "--controller-node", "my_pi")
    assert s["status"] == "ok" and s["samples"] == 20 and s["uncertified_applied"] == 0, s
    # measured with clock_period_s: 0 (the frozen clock): 4 of 20 filter fallbacks, 2x the wall time
    assert s["fallbacks"] == 0 and s["filter_fallbacks"] == 0, s
    u_d = [r["u_d"] for r in sorted(_records(out, "filter"), key=lambda r: r["filter"])]
    assert len(u_d) >= 20 and u_d == _answers(out / "logs" / "controller.log")[:len(u_d)]
    ts = [int(ln.split("=", 1)[1]) for ln in (out / "logs" / "controller.log").read_text().splitlines()
          if ln.startswith("timer t_ns=")]
    assert any(t % (300 * 10**9) for t in ts), ts[:40]    # ticks between two samples' t_k
    assert all(b >= a for a, b in zip(ts, ts[1:])), "sim time went backwards"


def test_the_plant_clock_stays_below_the_next_sample_while_it_waits(tmp_path):
    """The plant alone (nobody answers): /clock rises from t_0 = 0 at wall rate while it waits,
    strictly below t_1 = 300 s, then the missed step publishes exactly t_1."""
    from rclpy.node import Node
    from rclpy.qos import QoSProfile
    from rosgraph_msgs.msg import Clock as ClockMsg
    with domain() as did:
        plant = start(["-m", "glyco_ros.node_launcher", "perfusion_sim.node", "--ros-args", "-p",
                       "mode:=lockstep", "-p", "autostart:=true", "-p", "step_timeout_s:=1.5",
                       "-p", "samples:=2"], did, tmp_path, "plant")
        try:
            with ros_context(did) as (ctx, executor):
                node = Node("clock_probe", context=ctx)
                executor.add_node(node)
                seen: list[int] = []
                node.create_subscription(ClockMsg, "/clock", lambda m: seen.append(
                    m.clock.sec * 10**9 + m.clock.nanosec), QoSProfile(depth=1000))
                assert wait_until(lambda: any(t >= 300 * 10**9 for t in seen), timeout=60,
                                  spin=executor), (seen[-5:], plant.log_text()[-1500:])
                node.destroy_node()
        finally:
            plant.stop()
    before = [t for t in seen if t < 300 * 10**9]
    assert len(before) >= 20 and 0 < max(before) < 300 * 10**9, before[-5:]
    assert all(b >= a for a, b in zip(seen, seen[1:])), "sim time went backwards"
    assert 300 * 10**9 in seen
    # at wall rate: ~1.5 s waited before the missed step
    assert 0.5e9 < max(before) < 5e9, max(before)


def test_only_the_supervisor_may_release_the_controller_pin(tmp_path):
    """`controller_restarts` (the supervisor respawned the controller: the filter releases its
    u_desired pin) is refused from any other node, by caller identity, and accepted from the
    supervisor's name."""
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    with domain() as did:
        filt = start(["-m", "glyco_ros.node_launcher", "safety_filter_node.node", "--ros-args", "-r",
                      "__ns:=/perfusion"], did, tmp_path, "filter")
        try:
            with ros_context(did) as (ctx, executor):
                results = {}
                for name in ("intruder", "glyco_guard_supervisor"):
                    node = Node(name, namespace="/perfusion", context=ctx, start_parameter_services=False)
                    executor.add_node(node)
                    client = AsyncParameterClient(node, "/perfusion/safety_filter")
                    assert wait_until(lambda: client.services_are_ready(), timeout=60, spin=executor), \
                        filt.log_text()[-1500:]
                    future = client.set_parameters([Parameter("controller_restarts", value=1)])
                    assert wait_until(future.done, timeout=30, spin=executor)
                    results[name] = future.result().results[0]
                    executor.remove_node(node)
                    node.destroy_node()
        finally:
            filt.stop()
    refused, accepted = results["intruder"], results["glyco_guard_supervisor"]
    assert not refused.successful and "may be set only by /perfusion/glyco_guard_supervisor, not " \
        "/perfusion/intruder" in refused.reason, refused.reason
    assert accepted.successful, accepted.reason
