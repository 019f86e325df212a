"""Caller identity of parameter-service requests, over real DDS between real processes.

Why: θ may be changed only by the margin adaptor; a set_parameters call from any other node must be
rejected, counted and reported with that node's name and GID (glyco_ros.caller_identity).
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

sys.path.insert(0, str(Path(__file__).resolve().parent / "helpers"))
from ros_fixtures import HELPERS, domain, ros_context, start, wait_until  # noqa: E402
from theta_owner import ThetaOwner  # noqa: E402

from glyco_ros import caller_identity  # noqa: E402
from glyco_ros.caller_identity import CallerAwareExecutor, current_caller  # noqa: E402

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)

OWNER = "/perfusion/theta_owner"
ALLOWED = "/perfusion/margin_adaptor"
REASON = re.compile(r"theta may be set only by (\S+), not (\S+) \(gid ([0-9a-f]{32})\)")


def theta_request(value: float):
    return [Parameter("theta", value=value).to_parameter_msg()]


def call(node: Node, executors, srv_type, name: str, request, timeout: float = 20.0):
    """One service call from `node`, spinning `executors` (each test Context has its own). The
    client is kept (until the node goes) so its endpoints stay in the graph for the GID checks."""
    client = node.create_client(srv_type, name)
    assert wait_until(client.service_is_ready, timeout, spin=_Spinner(executors)), \
        f"{name} not discovered"
    future = client.call_async(request)
    assert wait_until(future.done, timeout, spin=_Spinner(executors)), f"{name}: no response"
    return future.result()


class _Spinner:
    """spin_once over several executors (quacks like the `spin` argument of wait_until)."""

    def __init__(self, executors) -> None:
        self.executors = executors

    def spin_once(self, timeout_sec: float) -> None:
        for ex in self.executors:
            ex.spin_once(timeout_sec=timeout_sec / len(self.executors))


def endpoint_gids(node: Node, node_name: str) -> tuple[set[str], set[str]]:
    """GIDs of `node_name`'s response readers and request writers for the owner's set_parameters*."""
    readers, writers = set(), set()
    for svc in ("set_parameters", "set_parameters_atomically"):
        for e in node.get_subscriptions_info_by_topic(f"rr{OWNER}/{svc}Reply", no_mangle=True):
            if e.node_name == node_name:
                readers.add(bytes(e.endpoint_gid).hex())
        for e in node.get_publishers_info_by_topic(f"rq{OWNER}/{svc}Request", no_mangle=True):
            if e.node_name == node_name:
                writers.add(bytes(e.endpoint_gid).hex())
    return readers, writers


def test_only_the_allowed_node_sets_theta_across_processes(tmp_path):
    """Owner in its own process (spin_node); the allowed and a foreign setter in this process, each
    in its own Context (own DDS participant). The foreign set is rejected with the foreign node's
    name and the GID its endpoint has in the graph; theta keeps the allowed value; both counted."""
    with domain() as did:
        owner = start([str(HELPERS / "theta_owner.py"), "--ros-args", "-r", "__ns:=/perfusion",
                       "-p", f"allowed_setter:={ALLOWED}"], did, tmp_path, "owner")
        try:
            with ros_context(did) as (ctx_a, ex_a), ros_context(did) as (ctx_b, ex_b):
                adaptor = Node("margin_adaptor", namespace="/perfusion", context=ctx_a)
                intruder = Node("intruder", namespace="/perfusion", context=ctx_b)
                ex_a.add_node(adaptor)
                ex_b.add_node(intruder)
                both = [ex_a, ex_b]

                ok = call(adaptor, both, SetParameters, f"{OWNER}/set_parameters",
                          SetParameters.Request(parameters=theta_request(0.3)))
                assert ok.results[0].successful, ok.results[0].reason

                bad = call(intruder, both, SetParameters, f"{OWNER}/set_parameters",
                           SetParameters.Request(parameters=theta_request(0.5)))
                assert not bad.results[0].successful
                m = REASON.fullmatch(bad.results[0].reason)
                assert m, bad.results[0].reason
                assert m.group(1) == ALLOWED and m.group(2) == "/perfusion/intruder"
                gid_single = m.group(3)

                atomic = call(intruder, both, SetParametersAtomically,
                              f"{OWNER}/set_parameters_atomically",
                              SetParametersAtomically.Request(parameters=theta_request(0.6)))
                assert not atomic.result.successful
                m = REASON.fullmatch(atomic.result.reason)
                assert m and m.group(2) == "/perfusion/intruder", atomic.result.reason
                gid_atomic = m.group(3)

                # the reported GIDs are the intruder's client endpoints in the graph: with Fast DDS
                # the header carries the client's response-reader GUID, not its request writer's
                # (the adaptor's participant may learn of the intruder's endpoints a little later)
                wait_until(lambda: {gid_single, gid_atomic} <= endpoint_gids(adaptor, "intruder")[0],
                           10, spin=_Spinner(both))
                readers, writers = endpoint_gids(adaptor, "intruder")
                assert {gid_single, gid_atomic} == readers, (gid_single, gid_atomic, readers)
                assert not readers & writers

                got = call(adaptor, both, GetParameters, f"{OWNER}/get_parameters",
                           GetParameters.Request(names=["theta"]))
                assert got.values[0].double_value == 0.3

                status = []
                latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
                adaptor.create_subscription(String, f"{OWNER}/status",
                                            lambda msg: status.append(json.loads(msg.data)), latched)
                assert wait_until(lambda: status and status[-1]["theta_rejections"] == 2, 20,
                                  spin=_Spinner(both)), status
                assert "/perfusion/intruder" in status[-1]["last_rejection"]
                adaptor.destroy_node()
                intruder.destroy_node()
        finally:
            result = owner.stop(timeout=10)
        assert result.returncode == 0 and result.signal == "SIGINT", owner.log_text()[-2000:]
        log = owner.log_text()
        assert "rejected: theta may be set only by" in log and "/perfusion/intruder" in log


def test_local_set_is_the_node_itself_and_plain_executor_fails_closed():
    """A set by the owner's own code (no service call) has no caller and is accepted; an owner spun
    by a plain (not caller-aware) executor cannot know the caller, so it refuses even the allowed
    node instead of accepting everyone."""
    with domain() as did, ros_context(did) as (ctx_o, _), ros_context(did) as (ctx_a, ex_a):
        ex_o = CallerAwareExecutor(context=ctx_o)
        owner = ThetaOwner(namespace="/perfusion", context=ctx_o)
        ex_o.add_node(owner)
        try:
            assert current_caller() is None
            assert owner.set_parameters([Parameter("theta", value=0.2)])[0].successful
            assert owner.accepted_from == ["<local>"]

            adaptor = Node("margin_adaptor", namespace="/perfusion", context=ctx_a)
            ex_a.add_node(adaptor)
            ok = call(adaptor, [ex_o, ex_a], SetParameters, f"{OWNER}/set_parameters",
                      SetParameters.Request(parameters=theta_request(0.3)))
            assert ok.results[0].successful, ok.results[0].reason
            assert owner.accepted_from == ["<local>", ALLOWED]
            assert current_caller() is None          # reset after the callback

            ex_o.remove_node(owner)
            plain = SingleThreadedExecutor(context=ctx_o)
            plain.add_node(owner)
            refused = call(adaptor, [plain, ex_a], SetParameters, f"{OWNER}/set_parameters",
                           SetParameters.Request(parameters=theta_request(0.4)))
            assert not refused.results[0].successful
            assert "not caller-aware" in refused.results[0].reason
            assert owner.get_parameter("theta").value == 0.3
            plain.shutdown()
        finally:
            owner.destroy_node()
            ex_o.shutdown()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


def test_async_callback_keeps_its_caller_and_lends_it_to_no_one():
    """An async service callback suspended on a future sees its own caller after the await; a
    second request handled meanwhile sees its caller, and a timer running meanwhile sees None."""
    from rclpy.callback_groups import ReentrantCallbackGroup
    from rclpy.task import Future
    from std_srvs.srv import Trigger

    with domain() as did, ros_context(did) as (ctx_s, _), ros_context(did) as (ctx_c, ex_c):
        ex_s = CallerAwareExecutor(context=ctx_s)
        server = Node("server", context=ctx_s)
        ex_s.add_node(server)
        group = ReentrantCallbackGroup()
        gate, seen = Future(), {}

        async def slow(request, response):
            seen["slow_before"] = current_caller()
            await gate
            seen["slow_after"] = current_caller()
            response.success = True
            return response

        def fast(request, response):
            seen["fast"] = current_caller()
            timer = server.create_timer(0.01, lambda: (seen.setdefault("timer", current_caller()),
                                                       timer.cancel(), gate.set_result(True)),
                                        callback_group=group)
            response.success = True
            return response

        server.create_service(Trigger, "slow", slow, callback_group=group)
        server.create_service(Trigger, "fast", fast, callback_group=group)
        a = Node("caller_a", context=ctx_c)
        b = Node("caller_b", context=ctx_c)
        ex_c.add_node(a)
        ex_c.add_node(b)
        spin = _Spinner([ex_s, ex_c])
        try:
            cli_a, cli_b = a.create_client(Trigger, "/slow"), b.create_client(Trigger, "/fast")
            assert wait_until(lambda: cli_a.service_is_ready() and cli_b.service_is_ready(), 20,
                              spin=spin)
            fut_a = cli_a.call_async(Trigger.Request())
            assert wait_until(lambda: "slow_before" in seen, 20, spin=spin)
            fut_b = cli_b.call_async(Trigger.Request())
            assert wait_until(lambda: fut_a.done() and fut_b.done(), 20, spin=spin), seen
            assert seen["timer"] is None
            assert seen["slow_before"] == seen["slow_after"]
            assert seen["slow_after"].service == "/slow" and seen["fast"].service == "/fast"
            resolver = caller_identity.CallerResolver(server)
            # never waits: the graph may list a client a little after its call, so the test waits
            assert wait_until(lambda: resolver.node_name(seen["slow_after"]) == "/caller_a", 10,
                              spin=spin)
            assert wait_until(lambda: resolver.node_name(seen["fast"]) == "/caller_b", 10, spin=spin)
            assert current_caller() is None
        finally:
            server.destroy_node()
            ex_s.shutdown()


def test_spin_node_still_reports_a_start_failure_as_fatal_exit_1(tmp_path):
    """spin_node now builds its own executor; a node that cannot start still exits 1 with FATAL."""
    import subprocess
    code = ("import sys\nfrom glyco_ros.ros_main import spin_node\n"
            "class Bad:\n    def __init__(self):\n        raise SystemExit('bad theta_max')\n"
            "sys.exit(spin_node(Bad))\n")
    with domain() as did:
        from ros_fixtures import child_env
        done = subprocess.run([sys.executable, "-c", code], env=child_env(did, tmp_path),
                              capture_output=True, text=True, timeout=60)
    assert done.returncode == 1 and "FATAL: bad theta_max" in done.stderr, done.stderr


def test_an_unknown_guid_is_held_on_the_timer_not_waited_for():
    """A GUID no client endpoint has: the resolver never sleeps (one look, '<unknown>' now); a
    held request is answered from the resolver's timer with '<unknown>' after `retry_s` while the
    executor keeps spinning; held again soon, it is answered at the next look (no second wait)."""
    import time
    from glyco_ros.caller_identity import UNKNOWN, CallerInfo, CallerResolver
    with domain() as did, ros_context(did) as (ctx, ex):
        node = Node("resolver", context=ctx)
        ex.add_node(node)
        try:
            resolver = CallerResolver(node, retry_s=0.3)
            ghost = CallerInfo(bytes(range(16)), "/resolver/set_parameters", 1)
            t0 = time.monotonic()
            assert resolver.node_name(ghost) == UNKNOWN and resolver.known(ghost) is None
            assert time.monotonic() - t0 < 0.1
            answers, spins = [], []
            resolver.hold(ghost, lambda named: answers.append((named, time.monotonic() - t0)))
            while not answers and time.monotonic() - t0 < 5.0:
                s0 = time.monotonic()
                ex.spin_once(timeout_sec=0.05)
                spins.append(time.monotonic() - s0)
            assert len(answers) == 1 and answers[0][0].node_name == UNKNOWN, answers
            assert answers[0][1] >= 0.3 and max(spins) < 0.2, (answers, max(spins))
            assert resolver.known(ghost) == UNKNOWN          # given up on: no second wait
            assert resolver.node_name(CallerInfo(None, "/resolver/set_parameters", 1)) == UNKNOWN
        finally:
            node.destroy_node()


def test_nodes_sharing_the_owners_participant_are_told_apart():
    """In one Context all nodes share one DDS participant (one GUID prefix): the full GUID, not
    the prefix, must pick the node, so a co-located foreign node is still rejected by name."""
    with domain() as did, ros_context(did) as (ctx, _):
        ex = CallerAwareExecutor(context=ctx)
        owner = ThetaOwner(namespace="/perfusion", context=ctx)
        adaptor = Node("margin_adaptor", namespace="/perfusion", context=ctx)
        neighbour = Node("neighbour", namespace="/perfusion", context=ctx)
        for n in (owner, adaptor, neighbour):
            ex.add_node(n)
        try:
            ok = call(adaptor, [ex], SetParameters, f"{OWNER}/set_parameters",
                      SetParameters.Request(parameters=theta_request(0.25)))
            assert ok.results[0].successful, ok.results[0].reason
            bad = call(neighbour, [ex], SetParameters, f"{OWNER}/set_parameters",
                       SetParameters.Request(parameters=theta_request(0.5)))
            m = REASON.fullmatch(bad.results[0].reason)
            assert m and m.group(2) == "/perfusion/neighbour", bad.results[0].reason
            readers, _ = endpoint_gids(owner, "margin_adaptor")
            assert m.group(3) not in readers and m.group(3)[:24] == next(iter(readers))[:24]
            assert owner.get_parameter("theta").value == 0.25 and owner.theta_rejections == 1
        finally:
            for n in (owner, adaptor, neighbour):
                n.destroy_node()
            ex.shutdown()
