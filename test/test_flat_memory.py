"""Flat memory (issue #24 item 6): what the supervisor and the recorder keep per sample is bounded.

The supervisor's per-sample record goes to DIR/samples.jsonl (glyco_guard/run/sample_log.py) and only
the newest samples stay in memory; the recorder's MCAP chunk indexes go to a temporary file.
Growth over a whole run is measured by bench/soak.py; these pin the structures, not the timing.
"""
from __future__ import annotations

import errno
import json
import math
import time
import tracemalloc

import numpy as np

from glyco_guard.run import summary as run_summary
from glyco_guard.run import sample_log
from glyco_guard.run.record import AHEAD, RECENT, RECENT_STATUSES, REJECTED_KEPT, RunRecord
from glyco_guard.run.sample_log import SampleLog
from glyco_ros.status_msg import AdaptorStatus, FilterStatus


def _measurement(k: int, u: float) -> dict:
    m = {key: float(k) for key in sample_log.MEASUREMENT_KEYS}
    m.update(sample=k, u_applied=u, input_source=0.0 if k % 7 else 3.0, q_glc=1.0 + k / 1e4)
    return m


def _filter(k: int, u: float) -> FilterStatus:
    return FilterStatus(sample=k, u_d=u + 0.01, u_applied=u, theta=0.02, modified=k % 2 == 0,
                        certified=True, fallback="none" if k % 5 else "plan")


def _feed(record: RunRecord, n: int) -> None:
    """A lockstep run as the supervisor hears it: measurement k, the filter's answer k, the
    adaptor's state k; the plant applied the answer, reported with measurement k + 1."""
    for k in range(n):
        u = 0.5 + 0.4 * math.sin(k)
        assert record.add_measurement(_measurement(k, 0.5 + 0.4 * math.sin(k - 1)))
        record.add_filter(_filter(k, u), wall=1000.0 + k)
        record.add_adaptor(AdaptorStatus(k, phase="learning" if k < n // 2 else "monitoring",
                                         windows=k // 100))
    record.add_measurement(_measurement(n, 0.5 + 0.4 * math.sin(n - 1)))


def test_the_supervisors_record_stays_bounded_and_reads_back_whole(tmp_path):
    n = 3 * RECENT + 17
    record = RunRecord(samples=SampleLog(tmp_path / sample_log.FILE))
    _feed(record, n)
    for _ in range(3 * REJECTED_KEPT):
        record.reject("filter status without u_applied/u_d: {}")
    # in memory: the newest samples only (bounded, whatever n is) ...
    assert len(record.measured) <= 2 * RECENT and max(record.measured) == n
    for recent in (record.recent_filter, record.recent_adaptor):     # and without raw values
        assert len(recent) <= 2 * RECENT_STATUSES and max(recent) == n - 1, len(recent)
        assert all(not st.values for st in recent.values())
    assert len(record.rejected) == REJECTED_KEPT and record.rejected_count == 3 * REJECTED_KEPT
    assert record.latest_sample == n and record.max_windows == (n - 1) // 100
    assert record.last_adaptor.sample == n - 1
    # ... on disk: every one, one line each
    lines = (tmp_path / sample_log.FILE).read_text().splitlines()
    assert len(lines) == 3 * n + 1
    # and read back: the trajectory pairs the filter's answer k with the measurement after it
    tr = run_summary.trajectory_arrays(record)
    assert tr["k"].tolist() == list(range(n))
    assert np.array_equal(tr["u_applied"], tr["u_plant"])           # the plant applied the answer
    assert np.allclose(tr["u_desired"] - tr["u_applied"], 0.01)
    assert tr["fallback"][:6] == ["plan", "none", "none", "none", "none", "plan"]
    assert tr["input_source"][6:8] == ["safe", "certified"]           # what measurement k + 1 said
    assert tr["phase"][0] == "learning" and tr["phase"][-1] == "monitoring"
    assert tr["certified"].all() and tr["modified"][0] and not tr["modified"][1]
    s = record.read_samples()
    assert s.measurement_count == n + 1 and len(s.filter_ks) == n and s.adaptor_count == n
    assert s.filter_walls.tolist() == [1000.0 + k for k in range(n)]


def test_repeats_and_impossible_indices_are_not_recorded(tmp_path):
    record = RunRecord(samples=SampleLog(tmp_path / sample_log.FILE))
    _feed(record, 2 * RECENT)
    k = record.latest_sample
    assert not record.add_measurement(_measurement(k, 0.5))                 # a latched repeat
    assert not record.add_measurement(_measurement(k - RECENT // 2, 0.5))   # an older repeat
    assert not record.add_measurement(_measurement(k + AHEAD + 1, 0.5))     # the plant is not there
    assert not record.add_measurement(_measurement(k - RECENT, 0.5))        # too old to tell apart
    assert record.add_measurement(_measurement(k + 1, 0.5))
    assert record.read_samples().measurement_count == 2 * RECENT + 2


def test_a_later_status_of_a_sample_replaces_the_earlier_and_a_torn_line_is_skipped(tmp_path):
    record = RunRecord(samples=SampleLog(tmp_path / sample_log.FILE))
    _feed(record, 10)
    record.add_filter(_filter(3, 0.25), wall=2000.0)
    with (tmp_path / sample_log.FILE).open("a") as fh:
        fh.write('{"filter":4,"u_d":0.1')              # a supervisor killed mid-write
    s = sample_log.read(tmp_path / sample_log.FILE)
    assert s.f["u_applied"][3] == 0.25 and s.f["wall"][3] == 2000.0
    assert len(s.filter_ks) == 10


def test_a_full_disk_keeps_the_lines_in_memory_and_writes_them_when_it_can(tmp_path, monkeypatch):
    record = RunRecord(samples=SampleLog(tmp_path / sample_log.FILE))
    _feed(record, 5)
    real_write = sample_log.os.write

    def full(fd, data):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(sample_log.os, "write", full)
    record.add_filter(_filter(5, 0.3), wall=1.0)
    record.add_measurement(_measurement(6, 0.3))
    assert record.samples.held and "No space left" in record.samples.error
    assert not record.samples.flush_held()
    s = record.samples.read()                        # the summary still has every sample
    assert s.answered[5] and s.measured[6] and s.m["u_applied"][6] == 0.3
    monkeypatch.setattr(sample_log.os, "write", real_write)
    assert record.samples.flush_held() and record.samples.held is None
    rows = [json.loads(line) for line in (tmp_path / sample_log.FILE).read_text().splitlines()]
    assert len(rows) == 3 * 5 + 1 + 2 and rows[-2]["filter"] == 5 and rows[-1]["measurement"] == 6
    assert rows[-2]["fallback"] == "plan" and rows[-1]["u_applied"] == 0.3


def test_the_bag_writer_keeps_no_object_per_message(tmp_path):
    """mcap's Writer held one ChunkIndex per message (one chunk per message) until the bag closed:
    ~530 B per message, +4.8 MB per 1000 samples in the recorder; now they are in a temporary file."""
    from rosbags.highlevel import AnyReader

    from audit_recorder.bag_writer import BagWriter, write_metadata
    writer = BagWriter(tmp_path / "bag", fsync=False)
    writer.add_topic("/x", "std_msgs/msg/String")
    data = bytes([0, 1, 0, 0, 4, 0, 0, 0]) + b"abc\0"        # CDR of String(data="abc")
    writer.write("/x", data, time.time_ns(), time.time_ns())  # the first (lazy imports, channel)
    n = 5000
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for _ in range(n):
        writer.write("/x", data, time.time_ns(), time.time_ns())
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 20 * 1024, f"{grown} B for {n} messages"    # was ~2.6 MB
    writer.close()
    assert not [p for p in (tmp_path / "bag").iterdir() if p.suffix not in (".mcap", ".jsonl", ".yaml")]
    # metadata.yaml from the segment's statistics, channels and schemas, not its chunk indexes
    # (SeekingReader.get_summary() made one object per message: 88 -> 344 MB at a 50,000-sample close)
    tracemalloc.start()
    info = write_metadata(tmp_path / "bag")
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert info["message_count"] == n + 1 and info["topics_with_message_count"][0]["message_count"] == n + 1
    assert info["topics_with_message_count"][0]["topic_metadata"]["type"] == "std_msgs/msg/String"
    assert peak < 300 * 1024, f"{peak} B to summarise {n} messages"
    with AnyReader([tmp_path / "bag"]) as reader:                 # the index is whole: every message
        assert sum(1 for _ in reader.messages()) == n + 1
