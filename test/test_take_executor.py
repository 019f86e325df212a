"""TakeExecutor (glyco_ros/take_executor.py) serves what rclpy's executor serves: timers,
subscriptions (with and without message info), services (sync and async, with current_caller()),
client responses, guard conditions, entities created or destroyed by a callback, and a
PinnedSubscription's waitable — over real DDS inside one process."""
from __future__ import annotations

import pytest
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import Trigger

from glyco_ros.caller_identity import current_caller
from glyco_ros.pinned_input import PinnedSubscription
from glyco_ros.take_executor import TakeExecutor
from ros_fixtures import domain, ros_context, wait_until

pytestmark = pytest.mark.ros   # real DDS (pytest -m 'not ros' skips it)

QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)


def test_every_kind_of_entity_is_served():
    with domain() as did, ros_context(did) as (ctx, _):
        ex = TakeExecutor(context=ctx)
        node = Node("served", context=ctx)
        ex.add_node(node)
        try:
            seen = {"timer": 0, "plain": [], "info": [], "guard": 0, "callers": []}

            def timer_cb():
                seen["timer"] += 1
            node.create_timer(0.01, timer_cb)
            node.create_subscription(Float64, "a", lambda m: seen["plain"].append(m.data), QOS)
            node.create_subscription(Float64, "a", lambda m, i: seen["info"].append(i), QOS)
            gc = node.create_guard_condition(lambda: seen.__setitem__("guard", seen["guard"] + 1))

            def sync_srv(_req, resp):
                seen["callers"].append(current_caller())
                resp.success, resp.message = True, "sync"
                return resp

            async def async_srv(_req, resp):
                seen["callers"].append(current_caller())
                resp.success, resp.message = True, "async"
                return resp
            node.create_service(Trigger, "sync", sync_srv)
            node.create_service(Trigger, "async", async_srv)
            pub = node.create_publisher(Float64, "a", QOS)
            cli_s, cli_a = node.create_client(Trigger, "sync"), node.create_client(Trigger, "async")
            assert wait_until(lambda: pub.get_subscription_count() == 2 and cli_s.service_is_ready()
                              and cli_a.service_is_ready(), 20, spin=ex)
            for i in range(5):
                pub.publish(Float64(data=float(i)))
            gc.trigger()
            fut_s, fut_a = cli_s.call_async(Trigger.Request()), cli_a.call_async(Trigger.Request())
            assert wait_until(lambda: len(seen["plain"]) == 5 and len(seen["info"]) == 5 and
                              fut_s.done() and fut_a.done() and seen["guard"] == 1, 20, spin=ex), seen
            assert seen["plain"] == [0.0, 1.0, 2.0, 3.0, 4.0]
            assert all("source_timestamp" in i for i in seen["info"])
            assert (fut_s.result().message, fut_a.result().message) == ("sync", "async")
            assert {c.service for c in seen["callers"]} == {"/sync", "/async"}
            assert all(c is not None and c.gid is not None for c in seen["callers"])
            assert current_caller() is None
            assert wait_until(lambda: seen["timer"] >= 3, 5, spin=ex), seen["timer"]
        finally:
            node.destroy_node()
            ex.shutdown()


def test_entities_made_or_destroyed_in_a_callback_are_seen_at_the_next_wake():
    with domain() as did, ros_context(did) as (ctx, _):
        ex = TakeExecutor(context=ctx)
        node = Node("changing", context=ctx)
        ex.add_node(node)
        try:
            got, made = [], []
            pub = node.create_publisher(Float64, "b", QOS)

            def make():       # a timer that creates a subscription, then destroys itself
                made.append(node.create_subscription(Float64, "b", lambda m: got.append(m.data), QOS))
                node.destroy_timer(timer)
            timer = node.create_timer(0.01, make)
            assert wait_until(lambda: made and pub.get_subscription_count() == 1, 20, spin=ex)
            pub.publish(Float64(data=7.0))
            assert wait_until(lambda: got == [7.0], 20, spin=ex), got
            node.destroy_subscription(made[0])
            pub.publish(Float64(data=8.0))
            for _ in range(5):
                ex.spin_once(timeout_sec=0.05)
            assert got == [7.0] and len(made) == 1
        finally:
            node.destroy_node()
            ex.shutdown()


def test_a_pinned_subscription_is_taken_through_its_waitable():
    with domain() as did, ros_context(did) as (ctx, _):
        ex = TakeExecutor(context=ctx)
        node = Node("talker", context=ctx)
        ex.add_node(node)
        try:
            got = []
            pinned = PinnedSubscription(node, Float64MultiArray, "c", QOS,
                                        lambda m, i: got.append(m.data[0]), allowed_node="/talker")
            pub = node.create_publisher(Float64MultiArray, "c", QOS)
            assert wait_until(lambda: pub.get_subscription_count() == 1, 20, spin=ex)
            for i in range(3):
                pub.publish(Float64MultiArray(data=[float(i)]))
            assert wait_until(lambda: len(got) == 3, 20, spin=ex), got
            assert got == [0.0, 1.0, 2.0] and (pinned.accepted, pinned.foreign) == (3, 0)
            pinned.destroy()
        finally:
            node.destroy_node()
            ex.shutdown()
