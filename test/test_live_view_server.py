"""The live view's server in this process, on a real socket with a Foxglove protocol client: readers
made only while a client watches, the declared u_desired type, and the bag source's once-per-channel
hand-over (the whole run with --live: test_live_view.py; the pure parts: test_live_view_parts.py).
"""
import json
import sys
import time

import pytest

from audit_recorder.bag_writer import TYPESTORE
from ros_fixtures import HELPERS

sys.path.insert(0, str(HELPERS))
from foxglove_ws_client import FoxgloveClient  # noqa: E402

pytestmark = pytest.mark.ros   # DDS readers and a WebSocket server (pytest -m 'not ros' skips them)

NS = "/perfusion"


def test_sampled_view_reads_a_topic_only_while_a_client_watches_it(tmp_path):
    """Nobody watching: the view holds no reader, so the loop's writers have no one to send to.
    A client subscribing to q_glc makes the reader (its messages arrive); closing it drops it."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64

    from glyco_guard.live.server import LiveViewServer
    from ros_fixtures import domain, ros_context, wait_until

    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    with domain() as did, ros_context(did) as (ctx, executor):
        plant = rclpy.create_node("perfusion_sim", namespace=NS, context=ctx)
        executor.add_node(plant)
        pub = plant.create_publisher(Float64, "q_glc", latched)
        pub.publish(Float64(data=1.5))
        view = LiveViewServer(ctx, NS, port=0, rate_hz=20.0, cpu_clock=time.thread_time)
        try:
            assert f"{NS}/q_glc" in view.topics            # advertised from the start ...
            wait_until(lambda: False, timeout=1.0, spin=executor)
            assert pub.get_subscription_count() == 0 and view.stats()["readers_made"] == 0  # ... not read
            client = FoxgloveClient(f"ws://127.0.0.1:{view.port}", topics=[f"{NS}/q_glc"])
            try:
                assert wait_until(lambda: pub.get_subscription_count() == 1, 20, spin=executor)
                assert wait_until(lambda: client.of(f"{NS}/q_glc"), 20, spin=executor)  # the latched value
                pub.publish(Float64(data=1.6))
                assert wait_until(lambda: len(client.of(f"{NS}/q_glc")) >= 2, 20, spin=executor)
            finally:
                client.close()
            assert wait_until(lambda: pub.get_subscription_count() == 0, 20, spin=executor)
            assert view.stats()["readers_made"] == 1 and view.stats()["readers_at_end"] == 0
        finally:
            view.close()


def test_the_view_declares_u_desired_as_the_run_configures_it(tmp_path):
    """--controller-type JointState: the view's u_desired channel has the run's type, so its reader
    is no type conflict on the graph (issue #25) and a client decodes what the controller sends."""
    from glyco_guard.live.server import LiveViewServer
    view = LiveViewServer(None, NS, port=0, rate_hz=20.0, bag_root=tmp_path, cpu_clock=time.thread_time,
                          u_desired_type="JointState")
    try:
        assert view.core_topics["u_desired"] == "sensor_msgs/msg/JointState"
        assert view._specs[f"{NS}/u_desired"] == "sensor_msgs/msg/JointState"
        assert view._specs[f"{NS}/u_applied"] == "sensor_msgs/msg/JointState"
    finally:
        view.close()


def test_bag_sourced_view_reads_nothing_unwatched_and_hands_a_new_client_the_newest(tmp_path):
    """The bag source, with a real BagWriter and server, no ROS: while nobody watches the view
    reads no byte of the bag; a client subscribing to q_glc gets its newest recorded value at
    once (as a latched topic would), then each newer one, and the derived limits line with it;
    a topic that only appears in the bag later is advertised then."""
    from audit_recorder.bag_writer import BagWriter
    from glyco_guard.live.server import LiveViewServer
    from ros_fixtures import wait_until

    f64 = "std_msgs/msg/Float64"
    cdr = lambda v: bytes(TYPESTORE.serialize_cdr(TYPESTORE.types[f64](data=v), f64))  # noqa: E731
    w = BagWriter(tmp_path / "bag", fsync=False)
    w.add_topic(f"{NS}/q_glc", f64)
    for i, v in enumerate((1.50, 1.55, 1.60)):
        w.write(f"{NS}/q_glc", cdr(v), 10 + i, 10 + i)
    view = LiveViewServer(None, NS, port=0, rate_hz=20.0, bag_root=tmp_path,
                          limits={"q_glc_max": 1.67}, cpu_clock=time.thread_time)  # in-process
    try:
        assert f"{NS}/q_glc" in view.topics
        time.sleep(0.5)
        assert view.stats()["bag_bytes_read"] == 0 and view.stats()["source"] == "bag"
        client = FoxgloveClient(f"ws://127.0.0.1:{view.port}", topics=[f"{NS}/q_glc",
                                                                       "/glyco_guard/live/limits",
                                                                       f"{NS}/later"])
        try:
            assert wait_until(lambda: client.of(f"{NS}/q_glc"), 20)
            time.sleep(0.3)
            got = [TYPESTORE.deserialize_cdr(p, f64).data for _, p in client.of(f"{NS}/q_glc")]
            assert got == [1.60], got                      # the newest only, once
            w.write(f"{NS}/q_glc", cdr(1.62), 20, 20)
            assert wait_until(lambda: len(client.of(f"{NS}/q_glc")) == 2, 20)
            assert client.of(f"{NS}/q_glc")[-1] == (20, cdr(1.62))   # log time = the bag's
            assert json.loads(client.of("/glyco_guard/live/limits")[-1][1]) == {"q_glc_max": 1.67}
            w.add_topic(f"{NS}/later", f64)
            w.write(f"{NS}/later", cdr(7.0), 30, 30)
            assert wait_until(lambda: client.of(f"{NS}/later"), 20)
            assert view.stats()["readers_made"] == 0
        finally:
            client.close()
    finally:
        view.close()
        w.close()


# ------------------------------------------------------------------ the official Foxglove client

def test_bag_sourced_view_never_sends_a_client_a_message_twice_when_others_join(tmp_path):
    """The replay that hands a newly watched channel its newest message goes to that channel
    only: a second client joining q_glc (already watched) waits for the next value instead of
    re-sending the newest to both, and a client joining only the limits line (made from q_glc)
    gets that line at once without a repeat of q_glc for the first. Messages recorded with a log
    time below the channel's last (two writers on /diagnostics) go out at the channel's last."""
    from audit_recorder.bag_writer import BagWriter
    from glyco_guard.live.server import LiveViewServer
    from ros_fixtures import wait_until

    f64, diag = "std_msgs/msg/Float64", "diagnostic_msgs/msg/DiagnosticArray"
    cdr = lambda v: bytes(TYPESTORE.serialize_cdr(TYPESTORE.types[f64](data=v), f64))  # noqa: E731
    w = BagWriter(tmp_path / "bag", fsync=False)
    w.add_topic(f"{NS}/q_glc", f64)
    w.add_topic("/diagnostics", diag)
    empty = bytes(TYPESTORE.serialize_cdr(TYPESTORE.types[diag](
        header=TYPESTORE.types["std_msgs/msg/Header"](
            stamp=TYPESTORE.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=""),
        status=[]), diag))
    w.write(f"{NS}/q_glc", cdr(1.50), 10, 10)
    view = LiveViewServer(None, NS, port=0, rate_hz=20.0, bag_root=tmp_path,
                          limits={"q_glc_max": 1.67}, cpu_clock=time.thread_time)
    clients = []
    try:
        a = FoxgloveClient(f"ws://127.0.0.1:{view.port}", topics=[f"{NS}/q_glc", "/diagnostics"])
        clients.append(a)
        assert wait_until(lambda: len(a.of(f"{NS}/q_glc")) == 1, 20)       # the newest, at once
        b = FoxgloveClient(f"ws://127.0.0.1:{view.port}", topics=[f"{NS}/q_glc"])
        c = FoxgloveClient(f"ws://127.0.0.1:{view.port}", topics=["/glyco_guard/live/limits"])
        clients += [b, c]
        assert wait_until(lambda: len(c.of("/glyco_guard/live/limits")) == 1, 20)
        time.sleep(0.5)                                # several polls
        assert len(a.of(f"{NS}/q_glc")) == 1 and b.of(f"{NS}/q_glc") == [], \
            (a.of(f"{NS}/q_glc"), b.of(f"{NS}/q_glc"))
        w.write(f"{NS}/q_glc", cdr(1.55), 20, 20)
        assert wait_until(lambda: len(b.of(f"{NS}/q_glc")) == 1, 20)
        assert wait_until(lambda: len(c.of("/glyco_guard/live/limits")) == 2, 20)
        time.sleep(0.3)
        assert [t for t, _ in a.of(f"{NS}/q_glc")] == [10, 20] and b.of(f"{NS}/q_glc") == [
            (20, cdr(1.55))]
        # two writers' diagnostics, the second recorded with an earlier log time
        w.write("/diagnostics", empty, 50, 50)
        w.write("/diagnostics", empty, 40, 40)
        assert wait_until(lambda: len(a.of("/diagnostics")) == 2, 20)
        assert [t for t, _ in a.of("/diagnostics")] == [50, 50]
        assert view.stats()["log_time_raised"] == 1
    finally:
        for cl in clients:
            cl.close()
        view.close()
        w.close()
