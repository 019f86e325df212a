"""The recorder's hot path (TakeLoop) over real DDS, and the executor tick that serves its parameters."""
import time

import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from audit_recorder.bag_writer import TYPESTORE
from audit_recorder.segments import segment_paths
from audit_recorder.take_loop import TakeLoop, TakeLoopGroup
from ros_fixtures import domain, ros_context, start_recorder, wait_until
from test_audit_recorder import chain_counts

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)

TOPICS = ("a", "b", "c")
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def _value(raw: bytes) -> float:
    return TYPESTORE.deserialize_cdr(raw, "std_msgs/msg/Float64").data


def test_take_loop_drains_every_ready_subscription_and_the_executor_never_takes():
    with domain() as did, ros_context(did) as (ctx, executor):
        pub_node = Node("take_loop_pub", context=ctx)
        sub_node = Node("take_loop_sub", context=ctx)
        executor.add_node(sub_node)
        executor_calls = []
        got = {t: [] for t in TOPICS}
        group, loop = TakeLoopGroup(), TakeLoop(ctx)
        pubs = {}
        for t in TOPICS:
            sub = sub_node.create_subscription(Float64, t, executor_calls.append, RELIABLE,
                                               callback_group=group, raw=True)
            loop.add(sub, lambda raw, info, t=t: got[t].append((_value(raw), info)))
            pubs[t] = pub_node.create_publisher(Float64, t, RELIABLE)
        assert wait_until(lambda: all(p.get_subscription_count() for p in pubs.values()), 30)

        n = 200
        for i in range(n):  # bursts: every topic, back to back, faster than one wake-up each
            for t in TOPICS:
                pubs[t].publish(Float64(data=float(i)))
        wakes, deadline = 0, time.monotonic() + 30
        while sum(map(len, got.values())) < n * len(TOPICS) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.0)  # must not take the loop's messages
            wakes += bool(loop.spin_once(0.05))
        for _ in range(5):
            executor.spin_once(timeout_sec=0.01)
        assert loop.spin_once(0.05) == 0  # nothing left, nothing taken twice

    assert executor_calls == []
    for t in TOPICS:
        assert [v for v, _ in got[t]] == [float(i) for i in range(n)], t  # complete, in order
        assert all(info["received_timestamp"] >= info["source_timestamp"] > 0 for _, info in got[t])
    assert wakes < n * len(TOPICS) / 2  # a wake-up drains what is ready, not one message


def test_take_loop_refuses_what_it_cannot_serve_alone():
    with domain() as did, ros_context(did) as (ctx, _):
        node = Node("take_loop_refuse", context=ctx)
        loop = TakeLoop(ctx)
        not_raw = node.create_subscription(Float64, "x", print, 10, callback_group=TakeLoopGroup())
        with pytest.raises(ValueError, match="raw"):
            loop.add(not_raw, print)
        shared = node.create_subscription(Float64, "y", print, 10, raw=True)
        with pytest.raises(ValueError, match="TakeLoopGroup"):
            loop.add(shared, print)
        assert loop.spin_once(0.01) == 0  # nothing to wait on: returns after the timeout


def test_parameters_are_served_while_recording(tmp_path):
    """The executor tick between recording waits answers parameter requests; a new segment size
    takes effect mid-run."""
    bag = tmp_path / "bag"
    with domain() as did:
        rec = start_recorder(did, tmp_path, "-r", "__ns:=/plant1", "-p", f"output_dir:={bag}")
        try:
            with ros_context(did) as (ctx, executor):
                node = Node("param_setter", namespace="/plant1", context=ctx)
                executor.add_node(node)
                pub = node.create_publisher(Float64, "y", RELIABLE)
                client = AsyncParameterClient(node, "audit_recorder")
                assert client.wait_for_services(30.0), rec.log_text()
                assert wait_until(lambda: pub.get_subscription_count() > 0, 60), rec.log_text()
                for i in range(50):
                    pub.publish(Float64(data=float(i)))
                    executor.spin_once(timeout_sec=0.002)
                assert wait_until(lambda: chain_counts(bag)["/plant1/y"] >= 50, 30)
                assert len(segment_paths(bag)) == 1
                future = client.set_parameters([Parameter("segment_max_bytes",
                                                          Parameter.Type.INTEGER, 2000)])
                t0 = time.monotonic()
                executor.spin_until_future_complete(future, timeout_sec=10.0)
                answered_s = time.monotonic() - t0
                assert future.done() and all(r.successful for r in future.result().results)
                for i in range(50, 150):
                    pub.publish(Float64(data=float(i)))
                    executor.spin_once(timeout_sec=0.002)
                assert wait_until(lambda: chain_counts(bag)["/plant1/y"] >= 150, 30)
        finally:
            result = rec.stop()
    assert result.returncode == 0, rec.log_text()
    assert answered_s < 5.0  # a hang guard; the tick is every 0.1 s
    assert len(segment_paths(bag)) > 2, rec.log_text()
