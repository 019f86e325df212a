"""SIGKILL of the recorder mid-run, then recover: every complete message is kept."""
import json
import shutil
import time

from rosbags.highlevel import AnyReader

from audit_recorder import hashchain
from audit_recorder.bag_writer import TYPESTORE, BagWriter
from audit_recorder.recover import recover
from audit_recorder.segments import is_finalised, segment_paths
from ros_fixtures import domain, start, start_recorder, wait_until
from test_audit_recorder import chain_counts, cli, talker_messages
import pytest

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)


def test_sigkill_then_recover_loses_at_most_the_message_in_flight(tmp_path):
    bag, log = tmp_path / "bag", tmp_path / "published.json"
    with domain() as did:
        rec = start_recorder(did, tmp_path, "-r", "__ns:=/plant1", "-p", f"output_dir:={bag}",
                             "-p", "segment_max_bytes:=6000")
        talker = None
        try:
            talker = start(["test/helpers/fake_graph.py", "--ros-args", "-r", "__ns:=/plant1",
                            "-p", "count:=150", "-p", "period:=0.03", "-p", f"log:={log}"],
                           did, tmp_path, "talker")
            assert wait_until(lambda: chain_counts(bag)["/plant1/y"] >= 15, 120), rec.log_text()
            t_kill = time.time_ns()
            killed = rec.kill()
            assert wait_until(log.exists, 120), talker.log_text()
        finally:
            rec.stop()
            if talker is not None:
                talker.stop()
    assert killed.returncode == -9
    assert not (bag / "metadata.yaml").exists()
    assert not is_finalised(segment_paths(bag)[-1])

    recovered = cli("recover", str(bag))
    assert recovered.returncode == 0, recovered.stderr
    assert all(is_finalised(p) for p in segment_paths(bag))
    verified = cli("verify", str(bag))
    assert verified.returncode == 0, verified.stdout

    got = talker_messages(bag)  # rosbags AnyReader needs the rebuilt metadata.yaml
    before_kill = [e for e in json.loads(log.read_text()) if e["t_ns"] < t_kill]
    expected = {}
    for e in before_kill:
        expected.setdefault(e["topic"], []).append(e["value"])
    missing = 0
    for topic, values in expected.items():
        recorded = got[topic]
        assert recorded == values[:len(recorded)], topic  # in order, unaltered, no gaps
        missing += len(values) - len(recorded)
    assert missing <= 1, (missing, {t: (len(v), len(got[t])) for t, v in expected.items()})


def _float64(value):
    from rosbags.typesys.stores.ros2_jazzy import std_msgs__msg__Float64 as Float64
    return bytes(TYPESTORE.serialize_cdr(Float64(data=value), "std_msgs/msg/Float64"))


def test_recover_handles_a_truncated_last_record(tmp_path):
    """Cut the last segment at every byte of its last write (chunk + message index).

    Whatever the cut, every complete message survives and the bag verifies: cutting only into the
    message index keeps all 20 (recover chains the last one), cutting into the chunk keeps 19.
    """
    live = tmp_path / "live"
    writer = BagWriter(live, fsync=False)
    writer.add_topic("/y", "std_msgs/msg/Float64")
    for i in range(19):
        writer.write("/y", _float64(float(i)), 1000 + i, 900 + i)
    segment = writer.segment_path
    size_19 = segment.stat().st_size
    writer.write("/y", _float64(19.0), 1019, 919)
    full = segment.read_bytes()
    lines = (live / hashchain.CHAIN_FILE).read_text().splitlines(keepends=True)
    kept_by_cut = []
    for cut in range(1, len(full) - size_19 + 1):
        bag = tmp_path / f"c{cut}" / "live"
        bag.mkdir(parents=True)
        (bag / segment.name).write_bytes(full[:len(full) - cut])
        # the crash came before the last chain line: the chain holds 19 records
        (bag / hashchain.CHAIN_FILE).write_text("".join(lines[:-1]))
        kept = recover(bag).messages_kept
        with AnyReader([bag], default_typestore=TYPESTORE) as reader:
            values = [reader.deserialize(raw, c.msgtype).data for c, _, raw in reader.messages()]
        assert values == [float(i) for i in range(kept)], cut
        assert hashchain.verify(bag).ok, cut
        kept_by_cut.append(kept)
    assert kept_by_cut[0] == 20 and kept_by_cut[-1] == 19
    assert kept_by_cut == sorted(kept_by_cut, reverse=True)

    # the other crash window: the message is complete, its chain line torn
    bag = tmp_path / "torn" / "live"
    shutil.copytree(live, bag)
    (bag / hashchain.CHAIN_FILE).write_text("".join(lines[:-1]) + lines[-1][:30])
    report = recover(bag)
    assert report.messages_kept == 20 and report.chained_by_recover == 1
    result = hashchain.verify(bag)
    assert result.ok and result.records == 20, result.message
    assert hashchain.read_chain(bag)[1][-1]["recovered"] is True


def _count_fsyncs(monkeypatch):
    """Patch os.fsync to record which file (by name) each call synced."""
    import os
    real, synced = os.fsync, []

    def counting(fd):
        synced.append(os.path.basename(os.readlink(f"/proc/self/fd/{fd}")))
        real(fd)
    monkeypatch.setattr(os, "fsync", counting)
    return synced


def test_fsync_schedule(tmp_path, monkeypatch):
    """interval 0: both files per message; a long interval: none per message, but at rollover
    (old segment + chain) and at close, so only an OS crash can cost (at most) an interval."""
    synced = _count_fsyncs(monkeypatch)
    strict = BagWriter(tmp_path / "strict", fsync_interval_s=0)
    strict.add_topic("/y", "std_msgs/msg/Float64")
    synced.clear()
    for i in range(5):
        strict.write("/y", _float64(float(i)), 1000 + i, 900 + i)
    assert synced == ["strict_0.mcap", hashchain.CHAIN_FILE] * 5
    strict.close()

    lazy = BagWriter(tmp_path / "lazy", fsync_interval_s=3600, segment_max_bytes=1200)
    lazy.add_topic("/y", "std_msgs/msg/Float64")
    synced.clear()
    i = 0
    while len(segment_paths(tmp_path / "lazy")) < 2:
        lazy.write("/y", _float64(float(i)), 1000 + i, 900 + i)
        i += 1
    # the write that rolled over: old segment finalised and synced, chain synced, new one created
    assert synced[:2] == ["lazy_0.mcap", hashchain.CHAIN_FILE] and "lazy_1.mcap" in synced
    synced.clear()
    lazy.write("/y", _float64(-1.0), 5000, 4900)
    assert synced == [] and not lazy.sync_if_due()
    lazy.fsync_interval_s = 0  # "due" now: the node's timer would sync both files
    assert lazy.sync_if_due() and synced == ["lazy_1.mcap", hashchain.CHAIN_FILE]
    assert not lazy.sync_if_due()  # nothing written since
    synced.clear()
    lazy.close()
    assert {"lazy_1.mcap", hashchain.CHAIN_FILE} <= set(synced)
    assert hashchain.verify(tmp_path / "lazy").ok
