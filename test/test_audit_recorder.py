"""Recorder end to end: real processes on a private domain, bag read back by rosbags and mcap_ros2."""
import json
import signal
import subprocess
import sys
from collections import Counter, defaultdict

import pytest

from mcap_ros2.reader import read_ros2_messages
from rosbags.highlevel import AnyReader

from audit_recorder import hashchain
from audit_recorder.bag_writer import TYPESTORE, read_metadata
from audit_recorder.segments import segment_paths
from ros_fixtures import REPO, domain, start, start_recorder, wait_until

FLOAT_TOPICS = ("/plant1/y", "/plant1/u_desired", "/plant1/u_plant")


def published_by_topic(path):
    out = defaultdict(list)
    for entry in json.loads(path.read_text()):
        out[entry["topic"]].append(entry["value"])
    return out


def chain_counts(bag):
    try:
        return Counter(c["topic"] for c in hashchain.read_chain(bag)[1])
    except FileNotFoundError:
        return Counter()


def talker_messages(bag):
    """What the bag holds from fake_graph, per topic, in order (via rosbags AnyReader)."""
    got = defaultdict(list)
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/parameter_events":
                if msg.node == "/plant1/fake_graph":
                    got[conn.topic] += [p.value.double_value for p in msg.changed_parameters
                                        if p.name == "theta"]
            elif conn.topic == "/diagnostics":
                got[conn.topic] += [s.message for s in msg.status if s.name == "fake_graph: plant"]
                got["recorder diagnostics"] += [s for s in msg.status
                                                if s.name == "audit_recorder: recording"]
            else:
                got[conn.topic].append(msg.data)
    return got


def cli(*args):
    return subprocess.run([sys.executable, "-m", "glyco_guard.cli", "bag", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.ros
def test_records_every_published_message(tmp_path):
    bag, log = tmp_path / "bag", tmp_path / "published.json"
    with domain() as did:
        rec = start_recorder(did, tmp_path, "-r", "__ns:=/plant1", "-p", f"output_dir:={bag}",
                             "-p", "segment_max_bytes:=8000")
        talker = None
        try:
            talker = start(["test/helpers/fake_graph.py", "--ros-args", "-r", "__ns:=/plant1",
                            "-p", "count:=300", "-p", "period:=0.005", "-p", f"log:={log}"],
                           did, tmp_path, "talker")
            assert wait_until(log.exists, 120), talker.log_text() + rec.log_text()
            published = published_by_topic(log)
            assert wait_until(lambda: all(chain_counts(bag)[t] >= len(v)
                                          for t, v in published.items()), 60), rec.log_text()
        finally:
            result = rec.stop()
            if talker is not None:
                talker.stop()
    assert result.returncode == 0, rec.log_text()
    assert "chain head" in rec.log_text()

    got = talker_messages(bag)
    for topic, values in published.items():
        assert got[topic] == values, topic
    assert got["/plant1/status"] == ["starting", "done"]  # latched one reached the late joiner
    assert sum(len(published[t]) for t in FLOAT_TOPICS) == 240
    own = got["recorder diagnostics"]
    assert own and all(s.level == 0 for s in own)  # OK, as a real byte

    # the same bag through the second, independent reader (mcap_ros2), segment by segment
    segments = segment_paths(bag)
    assert len(segments) > 1
    second = defaultdict(list)
    for seg in segments:
        for m in read_ros2_messages(str(seg), topics=list(FLOAT_TOPICS)):
            second[m.channel.topic].append(m.ros_msg.data)
            assert m.log_time_ns >= m.publish_time_ns
    assert {t: second[t] for t in FLOAT_TOPICS} == {t: published[t] for t in FLOAT_TOPICS}

    meta = read_metadata(bag)
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert meta["relative_file_paths"] == [s.name for s in segments]
    assert topics["/plant1/status"]["topic_metadata"]["offered_qos_profiles"][0]["durability"] \
        == "transient_local"
    assert topics["/plant1/y"]["topic_metadata"]["type_description_hash"] \
        == TYPESTORE.hash_rihs01("std_msgs/msg/Float64")
    assert sum(f["message_count"] for f in meta["files"]) == meta["message_count"]

    verified = cli("verify", str(bag))
    assert verified.returncode == 0 and verified.stdout.startswith("OK"), verified.stdout
    info = cli("info", str(bag))
    assert info.returncode == 0 and "/plant1/y" in info.stdout and "count 80" in info.stdout
    exported = cli("export", str(bag), "--csv", str(tmp_path / "bag.csv"))
    assert exported.returncode == 0, exported.stderr
    rows = (tmp_path / "bag.csv").read_text().splitlines()
    y_rows = [r.split(",") for r in rows if ",/plant1/y," in r and r.endswith(tuple("0123456789"))]
    assert [float(r[-1]) for r in y_rows if r[-2] == "data"] == published["/plant1/y"]


@pytest.mark.ros
def test_sigterm_closes_the_bag(tmp_path):
    bag = tmp_path / "bag"
    with domain() as did:
        rec = start_recorder(did, tmp_path, "-p", f"output_dir:={bag}")
        try:
            # the recorder records its own /diagnostics: wait for some, then SIGTERM
            assert wait_until(lambda: chain_counts(bag)["/diagnostics"] >= 2, 60), rec.log_text()
            rec.send_signal(signal.SIGTERM)
            returncode = rec.wait(30)
        finally:
            rec.stop()
    assert returncode == 0, rec.log_text()
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        assert reader.message_count >= 2
    assert hashchain.verify(bag).ok


@pytest.mark.ros
def test_sigint_takes_what_is_queued_before_closing(tmp_path):
    """A burst on a latched depth-1 topic, then SIGINT at once: nothing is overwritten or left behind.

    The recorder fsyncs every message here (fsync_interval_s 0: a few ms each), so when the signal
    comes most of the burst is still in its reader queue: a reader depth copied from the publisher (1)
    would keep only the newest sample, and a stop without a drain would drop the queue.
    """
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64

    from ros_fixtures import ros_context

    bag, n = tmp_path / "bag", 100
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    with domain() as did, ros_context(did) as (ctx, executor):
        node = Node("burst", namespace="/plant1", context=ctx)
        executor.add_node(node)
        pub = node.create_publisher(Float64, "burst", latched)
        rec = start_recorder(did, tmp_path, "-r", "__ns:=/plant1", "-p", f"output_dir:={bag}",
                             "-p", "fsync_interval_s:=0.0")
        try:
            assert wait_until(lambda: pub.get_subscription_count() > 0, 60, spin=executor), \
                rec.log_text()
            assert wait_until(lambda: "recording /plant1/burst" in rec.log_text(), 60), rec.log_text()
            for i in range(n):
                pub.publish(Float64(data=float(i)))
            assert pub.wait_for_all_acked()  # in the recorder's reader queue, not only sent
            rec.send_signal(signal.SIGINT)
            returncode = rec.wait(60)
        finally:
            result = rec.stop()
            node.destroy_node()
    log = rec.log_text()
    assert returncode == 0 and result.signal is None, log  # it stopped by itself on the one SIGINT
    assert "stop requested; drained" in log, log
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        values = [reader.deserialize(raw, c.msgtype).data for c, _, raw in reader.messages()
                  if c.topic == "/plant1/burst"]
    assert values == [float(i) for i in range(n)], log[-2000:]
    assert hashchain.verify(bag).ok
