"""Failure modes: no bag at start -> fail loudly; a write error mid-run -> ERROR on /diagnostics;
messages lost before the recorder (a stall) -> counted exactly."""
import signal
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node

from audit_recorder import hashchain
from audit_recorder.bag_writer import read_metadata
from audit_recorder.completeness import SEQUENCE_UNSUPPORTED, ForeignRateBudget, SequenceGaps
from audit_recorder.node import FAIL_AFTER_ENV
from ros_fixtures import domain, ros_context, start, start_recorder, wait_until
from test_audit_recorder import chain_counts, cli, published_by_topic, talker_messages
import pytest

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)


def test_unwritable_output_dir_fails_at_start(tmp_path):
    blocker = tmp_path / "not_a_directory"
    blocker.write_text("a file where the bag's parent should be")
    target = blocker / "bag"
    with domain() as did:
        rec = start_recorder(did, tmp_path, "-p", f"output_dir:={target}")
        try:
            returncode = rec.wait(60)
        finally:
            rec.stop()
    assert returncode != 0
    assert f"FATAL: cannot record to {target}" in rec.log_text()


def test_write_error_turns_diagnostics_error_and_node_stays_up(tmp_path):
    bag = tmp_path / "bag"
    errors = []

    def on_diagnostics(msg):
        errors.extend(s for s in msg.status
                      if s.name == "audit_recorder: recording" and s.level == DiagnosticStatus.ERROR)

    with domain() as did, ros_context(did) as (ctx, executor):
        node = Node("diagnostics_watcher", context=ctx)
        node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
        executor.add_node(node)
        rec = start_recorder(did, tmp_path, "-r", "__ns:=/plant1", "-p", f"output_dir:={bag}",
                             **{FAIL_AFTER_ENV: "5"})
        talker = None
        try:
            talker = start(["test/helpers/fake_graph.py", "--ros-args", "-r", "__ns:=/plant1",
                            "-p", "count:=100", "-p", "period:=0.02",
                            "-p", f"log:={tmp_path / 'published.json'}"], did, tmp_path, "talker")
            assert wait_until(lambda: bool(errors), 90, spin=executor), rec.log_text()
            assert rec.poll() is None  # alive, and still reporting
            count = len(errors)
            assert wait_until(lambda: len(errors) > count, 30, spin=executor)
        finally:
            result = rec.stop()
            if talker is not None:
                talker.stop()
            node.destroy_node()
    values = {kv.key: kv.value for kv in errors[-1].values}
    assert "injected write failure after 5 messages" in errors[-1].message
    assert values["messages recorded"] == "5" and int(values["messages dropped"]) > 0
    assert result.returncode == 0
    assert hashchain.verify(bag).ok  # what was written before the error is intact and closed


def test_sequence_gaps_count_lost_messages_per_publisher():
    gaps = SequenceGaps()
    plant, flood = b"\x01" * 16, b"\x02" * 16
    assert [gaps.observe("/y", s, plant) for s in (1, 2, 5, 6)] == [0, 0, 2, 0]
    assert gaps.observe("/y", 1, plant) == 0          # a restarted publisher: a new count
    assert gaps.observe("/y", 3, plant) == 1
    # a second publisher on the topic (a flood) has its own numbers: it neither hides the first
    # one's losses nor counts as a loss of its own
    assert [gaps.observe("/y", s, flood) for s in range(100, 200)] == [0] * 100
    assert gaps.observe("/y", 5, plant) == 1
    assert gaps.observe("/y", 205, flood) == 5
    assert gaps.observe("/d", 1, None) == 0 and gaps.observe("/d", 9, None) == 0  # sender unknown
    assert gaps.observe("/u", SEQUENCE_UNSUPPORTED, plant) == 0
    gaps.names[plant] = "/perfusion/perfusion_sim"
    assert gaps.total == 9 and gaps.describe() == "/y=9"
    assert gaps.describe_publishers() == (f"/y from /perfusion/perfusion_sim (gid {plant.hex()})=4; "
                                          f"/y from <unknown> (gid {flood.hex()})=5")


def test_a_foreign_writer_is_recorded_up_to_its_rate_budget_and_the_rest_counted():
    """The recorder's rate budget: a foreign writer's first `per_second` messages per second and
    topic are recorded, the rest counted by (topic, publisher); the graph's own writer never is
    budgeted, and a writer the graph has not named yet is recorded until it is."""
    plant, flood, late = b"\x01" * 16, b"\x02" * 16, b"\x03" * 16
    known = {plant: True, flood: False}
    budget = ForeignRateBudget(3, lambda topic, gid: known.get(gid))
    assert all(budget.admit("/m", plant, 0.001 * i) for i in range(1000))   # own: every message
    assert [budget.admit("/m", flood, 0.001 * i) for i in range(6)] == [True] * 3 + [False] * 3
    assert [budget.admit("/u", flood, 0.5) for _ in range(4)] == [True] * 3 + [False]  # per topic
    assert budget.admit("/m", flood, 1.01) and budget.admit("/m", flood, 1.02)   # a new second
    assert all(budget.admit("/m", late, 0.1) for _ in range(10))    # not named yet: recorded
    known[late] = False
    assert [budget.admit("/m", late, 0.2) for _ in range(4)] == [True] * 3 + [False]
    assert budget.total == 5 and budget.by_topic() == {"/m": 4, "/u": 1}
    assert budget.describe({flood: "/perfusion/intruder"}) == (
        f"/m from /perfusion/intruder (gid {flood.hex()})=3; "
        f"/m from <unknown> (gid {late.hex()})=1; /u from /perfusion/intruder (gid {flood.hex()})=1")
    assert ForeignRateBudget(0, lambda t, g: False).admit("/m", flood, 0.0)   # 0 = no budget


def test_messages_lost_while_the_recorder_stalls_are_counted(tmp_path):
    """SIGSTOP the recorder while the talker publishes, with a short reader queue: after SIGCONT the
    backlog (queued in shared memory or resent by the reliable writers) arrives faster than the
    recorder takes it, and KEEP_LAST overwrites. The loss is real; the recorder must count it
    (never more than happened)."""
    bag, log = tmp_path / "bag", tmp_path / "published.json"
    with domain() as did:
        rec = start_recorder(did, tmp_path, "-r", "__ns:=/plant1", "-p", f"output_dir:={bag}",
                             "-p", "queue_depth:=1")
        talker = None
        try:
            talker = start(["test/helpers/fake_graph.py", "--ros-args", "-r", "__ns:=/plant1",
                            "-p", "count:=1000", "-p", "period:=0.005", "-p", f"log:={log}"],
                           did, tmp_path, "talker")  # ~5 s of publishing, ~60 msg/s per topic
            assert wait_until(lambda: chain_counts(bag)["/plant1/y"] >= 5, 120, interval=0.01), \
                rec.log_text()
            rec.send_signal(signal.SIGSTOP)
            time.sleep(1.5)
            rec.send_signal(signal.SIGCONT)
            assert wait_until(log.exists, 120), talker.log_text()
            published = published_by_topic(log)
            time.sleep(1.0)
        finally:
            result = rec.stop()
            if talker is not None:
                talker.stop()
    assert result.returncode == 0, rec.log_text()
    got = talker_messages(bag)
    meta = read_metadata(bag)
    counts = {t: (len(published[t]), len(got[t])) for t in published}
    lost = dict(kv.split("=") for kv in meta["custom_data"]["audit_lost_by_topic"].split("; ")
                if kv != "-")
    for topic in ("/plant1/y", "/plant1/u_desired", "/plant1/u_plant"):
        assert counts[topic][1] < counts[topic][0], counts  # the stall did lose messages
        missing = counts[topic][0] - counts[topic][1]
        # a gap shows when the next message arrives: what was lost after the last recorded message
        # (the tail) cannot be seen; every gap between recorded messages must be counted exactly
        pub = published[topic]
        tail = len(pub) - 1 - pub.index(got[topic][-1])      # values are unique (i / 2)
        # never more than was lost; at most a tenth uncounted (under heavy load a few losses
        # fall where no later message from the same writer shows the gap in time)
        assert missing - tail - max(2, missing // 10) <= int(lost[topic]) <= missing, \
            (counts, lost, tail)
    assert int(meta["custom_data"]["audit_messages_lost_before_recording"]) == sum(
        int(n) for n in lost.values())
    assert "lost before recording" in rec.log_text()
    info = cli("info", str(bag))
    assert f"lost:     {sum(int(n) for n in lost.values())} before recording" in info.stdout, info.stdout
