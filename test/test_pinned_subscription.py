"""PinnedSubscription over real DDS between processes: only the pinned node's messages get through,
others are reported with the node name and GID the ROS graph has for them.

Senders are told apart by payload (pinned_talker publishes [code, seq, t]): talker code 1,
intruder code 2. The listener runs in this process with its own Context and executor.
"""
from __future__ import annotations

import os
import re
import time

import pytest
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from glyco_ros._rclpy_internals import RMW_GID_STORAGE_SIZE, ExcludedGroup, take_with_gid
from glyco_ros.pinned_input import PinnedSubscription
from ros_fixtures import HELPERS, domain, ros_context, start, wait_until

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)

TALKER, INTRUDER = 1.0, 2.0


def _qos():
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)   # as pinned_talker


def _talker(name: str, code: float, count: int, did: int, tmp, period: float = 0.02):
    return start([str(HELPERS / "pinned_talker.py"), name, str(code), str(count), str(period)],
                 did, tmp, name)


def _endpoint_gids(node: Node, topic: str = "/u_applied") -> dict[str, bytes]:
    """Node FQN -> the GID the ROS graph has for its publisher on `topic`."""
    return {f"{i.node_namespace.rstrip('/')}/{i.node_name}": bytes(i.endpoint_gid)
            for i in node.get_publishers_info_by_topic(topic)}


class _Record:
    """Collects what a PinnedSubscription delivered, by payload."""

    def __init__(self) -> None:
        self.accepted: list[tuple[float, int]] = []
        self.foreign: list[tuple[float, int, str, bytes]] = []

    def on_message(self, msg, info) -> None:
        self.accepted.append((msg.data[0], int(msg.data[1])))

    def on_foreign(self, msg, info, node_name) -> None:
        assert msg is None          # a rejected message is never deserialised
        self.foreign.append((info.publication_sequence_number, info.size, node_name,
                             info.publisher_gid))


def test_taken_gid_is_the_publishers_endpoint_gid(tmp_path):
    """The ctypes layout is right only if the GID rmw reports per message is the 16-byte
    endpoint_gid the graph lists for the talker (and the timestamps/sequence numbers are sane)."""
    with domain() as did, ros_context(did) as (ctx, executor):
        node = Node("listener", context=ctx)
        sub = node.create_subscription(Float64MultiArray, "u_applied", lambda _m: None, _qos(),
                                       callback_group=ExcludedGroup(), raw=True)
        talker = _talker("talker", TALKER, 5, did, tmp_path)
        try:
            got = []

            def take_all() -> bool:
                while (taken := take_with_gid(sub)) is not None:
                    got.append(taken)
                return len(got) >= 5
            assert wait_until(take_all, timeout=30), talker.log_text()
            gids = _endpoint_gids(node)
        finally:
            talker.stop()
        assert RMW_GID_STORAGE_SIZE == 16 and len(gids["/talker"]) == 16
        assert [int(m.data[1]) for m, _ in got] == [0, 1, 2, 3, 4]
        assert {info.publisher_gid for _, info in got} == {gids["/talker"]}
        seqs = [info.publication_sequence_number for _, info in got]
        assert seqs == list(range(seqs[0], seqs[0] + 5))
        for msg, info in got:
            # the talker stamps its send time in the payload: rmw's source timestamp follows it
            assert 0 <= info.source_timestamp_ns - msg.data[2] < 1e9
            assert info.source_timestamp_ns <= info.received_timestamp_ns
            assert abs(time.time_ns() - info.received_timestamp_ns) < 60e9
        assert take_with_gid(sub) is None   # nothing left: RCL_RET_SUBSCRIPTION_TAKE_FAILED
        node.destroy_node()


def test_pinned_to_talker_rejects_and_reports_the_intruder(tmp_path):
    """Talker and intruder publish 20 messages each at the same time on u_applied: exactly the
    talker's reach on_message, in order; the intruder's are reported with '/intruder' and its GID."""
    with domain() as did, ros_context(did) as (ctx, executor):
        node = Node("plant", context=ctx)
        executor.add_node(node)
        rec = _Record()
        pinned = PinnedSubscription(node, Float64MultiArray, "u_applied", _qos(), rec.on_message,
                                    rec.on_foreign, allowed_node="/talker")
        talker = _talker("talker", TALKER, 20, did, tmp_path)
        intruder = _talker("intruder", INTRUDER, 20, did, tmp_path)
        try:
            assert wait_until(lambda: len(rec.accepted) >= 20 and len(rec.foreign) >= 20,
                              timeout=40, spin=executor), (rec.accepted, rec.foreign,
                                                           intruder.log_text())
            gids = _endpoint_gids(node)
        finally:
            talker.stop()
            intruder.stop()
        assert rec.accepted == [(TALKER, i) for i in range(20)]
        seqs = [seq for seq, _, _, _ in rec.foreign]      # the intruder's 20, in its order
        assert len(seqs) == 20 and seqs == sorted(seqs) and seqs[-1] - seqs[0] == 19, seqs
        assert {(name, gid) for _, _, name, gid in rec.foreign} == {("/intruder", gids["/intruder"])}
        assert len(gids["/intruder"]) == 16 and gids["/intruder"] != gids["/talker"]
        assert (pinned.accepted, pinned.foreign) == (20, 20)
        entry = pinned.foreign_publishers[gids["/intruder"].hex()]
        assert (entry.node_name, entry.count) == ("/intruder", 20)
        assert list(pinned.foreign_publishers) == [gids["/intruder"].hex()]
        pinned.destroy()
        node.destroy_node()


def test_a_message_above_max_bytes_is_refused_before_it_is_copied(tmp_path):
    """Even the pinned publisher's message is refused past `max_bytes`: counted as oversized and
    reported through on_foreign with its sender and size, never deserialised."""
    with domain() as did, ros_context(did) as (ctx, executor):
        node = Node("plant", context=ctx)
        executor.add_node(node)
        rec = _Record()
        pinned = PinnedSubscription(node, Float64MultiArray, "u_applied", _qos(), rec.on_message,
                                    rec.on_foreign, allowed_node="/talker",
                                    max_bytes=16)
        talker = _talker("talker", TALKER, 5, did, tmp_path)
        try:
            assert wait_until(lambda: len(rec.foreign) >= 5, timeout=30, spin=executor), \
                talker.log_text()
        finally:
            talker.stop()
        assert rec.accepted == [] and pinned.oversized == 5 and pinned.accepted == 0
        assert all(size > 16 and name.startswith("/talker (oversized message: ")
                   and name.endswith(f"{size} bytes, bound 16)") for _, size, name, _ in rec.foreign)
        pinned.destroy()
        node.destroy_node()


def test_predicate_allowed_node(tmp_path):
    """A callable allowed_node sees the publisher's fully-qualified node name."""
    with domain() as did, ros_context(did) as (ctx, executor):
        node = Node("plant", context=ctx)
        executor.add_node(node)
        rec, seen = _Record(), []
        pinned = PinnedSubscription(node, Float64MultiArray, "u_applied", _qos(), rec.on_message,
                                    rec.on_foreign,
                                    allowed_node=lambda name: seen.append(name) or name == "/intruder")
        intruder = _talker("intruder", INTRUDER, 5, did, tmp_path)
        try:
            assert wait_until(lambda: len(rec.accepted) >= 5, timeout=30, spin=executor)
        finally:
            intruder.stop()
        assert rec.accepted == [(INTRUDER, i) for i in range(5)] and not rec.foreign
        assert set(seen) == {"/intruder"}
        pinned.destroy()
        node.destroy_node()


def test_tofu_pins_the_first_sole_publisher(tmp_path):
    """allowed_node=None: the talker, alone on the topic, is pinned by its first message; an
    intruder that joins later is foreign."""
    with domain() as did, ros_context(did) as (ctx, executor):
        node = Node("plant", context=ctx)
        executor.add_node(node)
        rec = _Record()
        pinned = PinnedSubscription(node, Float64MultiArray, "u_applied", _qos(), rec.on_message,
                                    rec.on_foreign, allowed_node=None)
        talker = _talker("talker", TALKER, -1, did, tmp_path)
        intruder = None
        try:
            assert wait_until(lambda: len(rec.accepted) >= 3, timeout=30, spin=executor)
            assert pinned.pinned_node == "/talker"
            intruder = _talker("intruder", INTRUDER, 10, did, tmp_path)
            assert wait_until(lambda: len(rec.foreign) >= 10, timeout=30, spin=executor)
            gids = _endpoint_gids(node)
        finally:
            talker.stop()
            if intruder is not None:
                intruder.stop()
        assert pinned.pinned_gid == gids["/talker"]
        assert {code for code, _ in rec.accepted} == {TALKER}
        seqs = [seq for _, seq in rec.accepted]
        assert seqs == list(range(len(seqs)))   # from the talker's first message on, none lost
        assert [(n, g) for _, _, n, g in rec.foreign] == [("/intruder", gids["/intruder"])] * 10
        pinned.destroy()
        node.destroy_node()


@pytest.mark.parametrize("ending", ["sigint", "sigkill"])
def test_tofu_re_pins_a_restarted_publisher(tmp_path, ending):
    """Trust on first use re-pins as a named pin does (issue #25): the pinned talker ends (a clean
    exit leaves the graph; a SIGKILLed one stays listed until its lease ends, but falls silent) and
    a new process, a new GID, is pinned once it is the only other writer; its messages get through."""
    import signal as _signal
    with domain() as did, ros_context(did) as (ctx, executor):
        node = Node("plant", context=ctx)
        executor.add_node(node)
        rec = _Record()
        pinned = PinnedSubscription(node, Float64MultiArray, "u_applied", _qos(), rec.on_message,
                                    rec.on_foreign, allowed_node=None, takeover_after_s=1.0)
        first = _talker("talker", TALKER, -1, did, tmp_path)
        second = None
        try:
            assert wait_until(lambda: len(rec.accepted) >= 3, timeout=30, spin=executor)
            old_gid = pinned.pinned_gid
            if ending == "sigkill":
                os.kill(first.pid, _signal.SIGKILL)
                wait_until(lambda: first.poll() is not None, timeout=10)
            else:
                first.stop()
            n_before = len(rec.accepted)
            second = _talker("talker2", INTRUDER, -1, did, tmp_path)
            assert wait_until(lambda: any(code == INTRUDER for code, _ in rec.accepted[n_before:]),
                              timeout=30, spin=executor), (rec.foreign[-3:], second.log_text())
            # pinned by GID at once; named once the graph has its node (discovery may lag)
            assert wait_until(lambda: pinned.pinned_node == "/talker2", timeout=30, spin=executor)
            gids = _endpoint_gids(node)
        finally:
            first.stop()
            if second is not None:
                second.stop()
        assert pinned.pinned_gid == gids["/talker2"] != old_gid and pinned.pinned_node == "/talker2"
        pinned.destroy()
        node.destroy_node()


def test_tofu_pins_nobody_while_two_publishers_are_on_the_topic(tmp_path):
    """Trust on first use needs a sole publisher: with two already in the graph, every message
    is foreign and nothing is pinned."""
    with domain() as did, ros_context(did) as (ctx, executor):
        node = Node("plant", context=ctx)
        executor.add_node(node)
        talker = _talker("talker", TALKER, -1, did, tmp_path)
        intruder = _talker("intruder", INTRUDER, -1, did, tmp_path)
        try:
            assert wait_until(lambda: len(_endpoint_gids(node)) == 2, timeout=30, spin=executor)
            rec = _Record()
            pinned = PinnedSubscription(node, Float64MultiArray, "u_applied", _qos(),
                                        rec.on_message, rec.on_foreign, allowed_node=None)
            assert wait_until(lambda: {n for _, _, n, _ in rec.foreign} == {"/talker", "/intruder"}
                              and len(rec.foreign) >= 20, timeout=30, spin=executor)
        finally:
            talker.stop()
            intruder.stop()
        assert rec.accepted == [] and pinned.accepted == 0 and pinned.pinned_gid is None
        assert {n for _, _, n, _ in rec.foreign} == {"/talker", "/intruder"}
        pinned.destroy()
        node.destroy_node()


def test_destroy_removes_the_subscription_from_the_graph():
    """destroy() takes the subscription (and its waitable) away: the graph lists no reader."""
    with domain() as did:
        with ros_context(did) as (ctx, executor):
            node = Node("plant", context=ctx)
            pinned = PinnedSubscription(node, Float64MultiArray, "u_applied", _qos(),
                                        lambda m, i: None)
            assert wait_until(lambda: len(node.get_subscriptions_info_by_topic("/u_applied")) == 1,
                              timeout=5.0)
            pinned.destroy()
            assert node.get_subscriptions_info_by_topic("/u_applied") == []
            assert node.waitables == [] or pinned._waitable not in node.waitables
            node.destroy_node()


def _without_rclpy_future_del(log: str) -> str:
    """`log` without Python's unraisable-exception report of rclpy's Future.__del__ on a Task
    whose __init__ a KeyboardInterrupt cut short (AttributeError: no attribute '_exception')."""
    return re.sub(r"Exception ignored in: <function Future.__del__ at 0x[0-9a-f]+>\n"
                  r"Traceback \(most recent call last\):\n(?:  .*\n)+?"
                  r"AttributeError: 'Task' object has no attribute '_exception'\n", "", log)


@pytest.mark.parametrize("mode", ["destroy", "no-destroy"])
def test_sigint_stops_a_process_using_it(tmp_path, mode):
    """SIGINT to a node receiving pinned messages ends it with exit 0 on the first signal, also
    when the node is destroyed without `destroy()` (no crash, no hang)."""
    with domain() as did:
        talker = _talker("talker", TALKER, -1, did, tmp_path, period=0.005)
        listener = start([str(HELPERS / "pinned_listener.py"), mode], did, tmp_path,
                         "listener")
        try:
            assert wait_until(lambda: "first accepted" in listener.log_text(), timeout=30), \
                listener.log_text()
            time.sleep(0.5)   # messages flowing
        finally:
            result = listener.stop(timeout=10)
            talker.stop()
        log = listener.log_text()
        assert (result.returncode, result.signal) == (0, "SIGINT"), log
        # rclpy's SIGINT handler raises KeyboardInterrupt wherever the interpreter is; landing in
        # rclpy's own Future.__init__ it leaves a half-built Task whose __del__ then prints an
        # "Exception ignored" traceback at exit (seen once in a fresh-clone CI run, exit code 0,
        # counts right). That rclpy race is not this test's subject; any other traceback is.
        assert "Traceback" not in _without_rclpy_future_del(log) and "terminate called" not in log, log
        counts = re.search(r"^accepted (\d+) foreign (\d+) threads (.*)$", log, re.M)
        assert counts and int(counts[1]) > 10 and counts[2] == "0", log
        assert "pinned:" not in counts[3], log   # no take thread of ours
