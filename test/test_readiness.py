"""`~/ready` answers from the node's own endpoint: the controller is ready only once its own
participant has matched the filter's u_desired reader, and a reader it can never match (incompatible
QoS) neither counts nor blocks it."""
from __future__ import annotations

import pytest
import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from ros_fixtures import domain, ros_context, start, wait_until

pytestmark = pytest.mark.ros
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _ask(node, executor, client) -> Trigger.Response:
    """One answer of ~/ready; asked again every 3 s, as the supervisor does: a reply sent before the
    client's reply reader is matched is lost (Fast DDS "failed to send response (timeout)")."""
    assert wait_until(client.service_is_ready, timeout=60, spin=executor)
    for _ in range(10):
        future = client.call_async(Trigger.Request())
        if wait_until(future.done, timeout=3.0, spin=executor):
            return future.result()
        client.remove_pending_request(future)
    raise AssertionError("~/ready did not answer 10 calls in 30 s")


def test_controller_is_ready_only_when_the_filters_reader_is_matched(tmp_path):
    with domain() as did, ros_context(did) as (ctx, executor):
        controller = start(["-m", "controller_node.node", "--ros-args", "-r", "__ns:=/perfusion"],
                           did, tmp_path, "controller")
        try:
            asker = rclpy.create_node("asker", namespace="/perfusion", context=ctx)
            executor.add_node(asker)
            client = asker.create_client(Trigger, "controller/ready")
            first = _ask(asker, executor, client)
            assert not first.success
            assert "no reader of /perfusion/safety_filter" in first.message, first.message

            # a reader under the filter's name that asks for transient-local data never matches
            # a volatile writer: it is not the filter's reader, and does not count
            echo = rclpy.create_node("safety_filter", namespace="/perfusion", context=ctx)
            executor.add_node(echo)
            echo.create_subscription(Float64, "u_desired", lambda _m: None, LATCHED)
            wait_until(lambda: False, timeout=1.0, spin=executor)      # let discovery run
            assert not _ask(asker, executor, client).success

            filt = rclpy.create_node("safety_filter", namespace="/perfusion", context=ctx)
            executor.add_node(filt)
            filt.create_subscription(Float64, "u_desired", lambda _m: None, RELIABLE)
            assert wait_until(lambda: _ask(asker, executor, client).success, timeout=30,
                              spin=executor)
            assert _ask(asker, executor, client).message == "connected"
        finally:
            controller.stop()


def test_graph_not_ready_names_who_is_seen_on_each_short_topic():
    """The supervisor's time-out says, per missing topic, which subscribers its graph does show
    (the multi-host flake left no trace of whose readers were missing)."""
    from rclpy.node import Node

    from glyco_guard.run.ready import wait_ready
    with domain() as did, ros_context(did) as (ctx, executor):
        sup = Node("sup", namespace="/perfusion", context=ctx)
        reader = Node("reader", namespace="/perfusion", context=ctx)
        reader.create_subscription(Float64, "q_glc", lambda _: None, 1)
        executor.add_node(sup)
        executor.add_node(reader)
        assert wait_until(lambda: sup.count_subscribers("/perfusion/q_glc") == 1, spin=executor)
        with pytest.raises(RuntimeError) as exc:
            wait_ready(sup, executor, {}, {"/perfusion/q_glc": 2, "/perfusion/p_g0": 1}, timeout=1.0,
                        expect_publishers={"/perfusion/u_desired": 1})
    text = str(exc.value)
    assert "/perfusion/q_glc (2 subscriber(s) wanted, seen: /perfusion/reader)" in text
    assert "/perfusion/p_g0 (1 subscriber(s) wanted, seen: none)" in text
    assert "/perfusion/u_desired (1 publisher(s) wanted)" in text


def test_a_reader_of_another_type_neither_counts_nor_blocks_and_is_named():
    """Issue #24: a stray std_msgs/Float64 reader on u_applied (another participant: DDS never
    matches it with the JointState writer) held `~/ready` at "1 of 2 reader(s) matched" forever."""
    from sensor_msgs.msg import JointState

    from glyco_ros.readiness import serve_ready, writer_check
    with domain() as did, ros_context(did) as (ctx, executor), ros_context(did) as (ctx2, ex2):
        filt = rclpy.create_node("safety_filter", namespace="/perfusion", context=ctx)
        pub = filt.create_publisher(JointState, "u_applied", RELIABLE)
        serve_ready(filt, [writer_check(filt, pub, "/perfusion/perfusion_sim")])
        stray = rclpy.create_node("stray", namespace="/perfusion", context=ctx2)
        stray.create_subscription(Float64, "u_applied", lambda _m: None, RELIABLE)
        ex2.add_node(stray)
        plant = rclpy.create_node("perfusion_sim", namespace="/perfusion", context=ctx)
        plant.create_subscription(JointState, "u_applied", lambda _m: None, RELIABLE)
        asker = rclpy.create_node("asker", namespace="/perfusion", context=ctx)
        for n in (filt, plant, asker):
            executor.add_node(n)
        client = asker.create_client(Trigger, "safety_filter/ready")
        assert wait_until(lambda: len(filt.get_subscriptions_info_by_topic("/perfusion/u_applied")) == 2,
                          timeout=30, spin=executor)
        answer = None

        def ready():
            nonlocal answer
            answer = _ask(asker, executor, client)   # (named once discovery has its node)
            return answer.success and "type conflict" in answer.message
        assert wait_until(ready, timeout=30, spin=executor), answer.message
        assert answer.message.startswith("connected; type conflict: node /perfusion/stray subscribes "
                                         "/perfusion/u_applied as std_msgs/msg/Float64, the graph "
                                         "expects sensor_msgs/msg/JointState"), answer.message
