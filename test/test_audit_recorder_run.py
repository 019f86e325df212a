"""The recorder inside a real `glyco-guard run`: every message the graph published is in the bag.

A 200-sample lockstep run (~50 samples/s, ~11 messages per sample) as separate processes, recorder
included; then the bag is read back with rosbags AnyReader and, independently, mcap_ros2, and compared
with what the supervisor itself counted (summary.json) and saw (trajectory.csv).
"""
import csv
import json
import time
from collections import Counter, defaultdict

from mcap_ros2.reader import read_ros2_messages
from rosbags.highlevel import AnyReader

from audit_recorder.bag_writer import TYPESTORE
from audit_recorder.segments import segment_paths
from ros_fixtures import run_cli
from test_audit_recorder import cli
import pytest

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)

NS = "/perfusion"
SAMPLES = 200


def _values(status):
    return {kv.key: kv.value for kv in status.values}


def test_run_records_every_published_message(tmp_path):
    out = tmp_path / "run"
    s = run_cli(out, "--scenario", "smoke", "--samples", str(SAMPLES))
    exited = time.monotonic()   # CLOCK_MONOTONIC is system-wide: comparable with sample_times.json
    bag = out / "bag"
    assert s["samples"] == SAMPLES and s["measurements_received"] == SAMPLES + 1, s
    assert s["nodes"]["audit_recorder"]["exit_code"] == 0, s["nodes"]
    recorder_log = (out / "logs" / "audit_recorder.log").read_text()
    assert "chain head" in recorder_log, recorder_log[-3000:]
    # nothing lost, refused or left out by the foreign rate budget (every key of the losses says so)
    lost = s["recorder_lost_before_recording"]
    assert lost["total"] == 0 and set(lost.values()) == {0, "-"}, lost
    assert {"by_topic", "by_publisher", "refused_oversized", "foreign_not_recorded_rate_budget"} <= \
        set(lost), lost
    # every process's peak memory, the supervisor's too (issue #24: flat memory)
    assert set(s["max_rss_mb"]) == set(s["nodes"]) | {"supervisor"}, s["max_rss_mb"]
    assert all(0 < mb < 300 for mb in s["max_rss_mb"].values()), s["max_rss_mb"]
    # the supervisor streamed its per-sample record (samples.jsonl) as it heard it
    streamed = Counter(next(iter(json.loads(line)))
                       for line in (out / "samples.jsonl").read_text().splitlines())
    assert streamed == {"measurement": s["measurements_received"],
                        "filter": s["filter_statuses_received"],
                        "adaptor": s["adaptor_statuses_received"]}, streamed

    counts = Counter()
    u_applied, u_desired = [], []
    filter_status = {}                      # k -> status values, as the recorder got them
    theta_events = []                       # theta values set on the filter, in order
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        for conn, _, raw in reader.messages():
            counts[conn.topic] += 1
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == f"{NS}/u_applied":      # JointState: sample, u_applied, plan...
                assert list(msg.name[:2]) == ["sample", "u_applied"]
                assert int(msg.position[0]) == len(u_applied)    # every answer names its sample
                u_applied.append(msg.position[1])
            elif conn.topic == f"{NS}/u_desired":
                u_desired.append(msg.data)
            elif conn.topic == f"{NS}/safety_filter/status":
                v = _values(msg)
                filter_status[int(v["sample"])] = v
            elif conn.topic == "/parameter_events" and msg.node == f"{NS}/safety_filter":
                theta_events += [p.value for p in msg.changed_parameters if p.name == "theta"]

    # per topic: recorded == published, as counted by the supervisor
    expected = {f"{NS}/measurement": s["measurements_received"],
                f"{NS}/q_glc": s["measurements_received"],
                f"{NS}/p_g0": s["measurements_received"],
                f"{NS}/safety_filter/status": s["filter_statuses_received"],
                f"{NS}/margin_adaptor/status": s["adaptor_statuses_received"],
                f"{NS}/scenario/tick": s["ticks_published"],
                f"{NS}/u_applied": s["filter_statuses_received"]}
    assert {t: counts[t] for t in expected} == expected, counts
    assert counts[f"{NS}/u_desired"] >= SAMPLES, counts
    assert sorted(filter_status) == list(range(s["filter_statuses_received"]))

    # values: the bag says what the supervisor saw, sample by sample
    with (out / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["k"]) for r in rows] == list(range(SAMPLES))
    for r in rows:
        k = int(r["k"])
        assert u_applied[k] == float(r["u_applied"]), k
        assert float(filter_status[k]["u_applied"]) == float(r["u_applied"]), k
        assert float(filter_status[k]["theta"]) == float(r["theta"]), k
    # the filter's last theta change (the margin adaptor's set_parameters) is on /parameter_events
    thetas = [float(r["theta"]) for r in rows]
    changes = [b for a, b in zip(thetas, thetas[1:]) if b != a]
    assert changes, "the smoke scenario should move theta"
    assert theta_events and theta_events[-1].double_value == changes[-1], theta_events

    # the same bag through the second, independent reader, segment by segment
    second = Counter()
    second_u = defaultdict(list)
    for seg in segment_paths(bag):
        for m in read_ros2_messages(str(seg)):
            second[m.channel.topic] += 1
            if m.channel.topic == f"{NS}/u_applied":
                second_u[m.channel.topic].append(m.ros_msg.position[1])
    assert second == counts
    assert second_u[f"{NS}/u_applied"] == u_applied

    verified = cli("verify", str(bag))
    assert verified.returncode == 0 and verified.stdout.startswith("OK"), verified.stdout

    # the end of the run waited for exactly the per-sample messages, not for an idle recorder
    drain = s["recorder_drain"]
    per_sample = ("measurement", "u_desired", "u_applied", "q_glc", "p_g0", "safety_filter/status",
                  "margin_adaptor/status")
    assert drain["ok"] and drain["error"] == "" and drain["drain_s"] < 3.0, drain
    assert set(drain["published"]) == {f"{NS}/{t}" for t in per_sample}, drain
    assert drain["published"][f"{NS}/measurement"] == SAMPLES + 1, drain
    assert {t: counts[t] for t in drain["published"]} == drain["published"], (counts, drain)
    last_sample = json.loads((out / "sample_times.json").read_text())["t"][-1]
    # the settle-based wait alone took its 15 s timeout; stopping the nodes takes ~3-8 s under load
    assert exited - last_sample < 15.0, f"{exited - last_sample:.1f} s from the last sample to exit"

    # summary.json anchors the final chain head: exactly what verify --expect-head needs
    assert s["audit_chain_records"] == sum(counts.values()), (s["audit_chain_records"], counts)
    anchored = cli("verify", str(bag), "--expect-head", s["audit_chain_head"])
    assert anchored.returncode == 0 and s["audit_chain_head"] in anchored.stdout, anchored.stdout
    assert all(v["chain head"] == s["audit_chain_head"] for v in s["recorder"].values()), s["recorder"]


def test_run_reports_a_recorder_write_error(tmp_path):
    s = run_cli(tmp_path / "run", "--scenario", "smoke", "--samples", "60", expect_code=1,
                extra_env={"GLYCO_GUARD_RECORDER_FAIL_AFTER": "20"})
    assert s["samples"] == 60                        # the loop itself went on
    assert any(e["node"] == "audit_recorder" and "reported ERROR" in e["reason"] and
               "injected write failure" in e["reason"] for e in s["errors"]), s["errors"]
    assert s["status"] == "degraded"                  # the loop completed, the audit trail did not
    drain = s["recorder_drain"]   # the end did not wait out a timeout for a recorder that stopped
    assert not drain["ok"] and drain["drain_s"] < 3.0, drain
    assert "stopped writing: OSError: [Errno 5] injected write failure" in drain["error"], drain
    assert f"{NS}/measurement: " in drain["error"] and " of 61" in drain["error"], drain


def test_recorder_is_stopped_and_anchored_when_start_up_fails(tmp_path):
    """No drain without a counter, but the recorder is still stopped by the run (SIGINT, exit 0)."""
    import sys
    crash = f"{sys.executable} -c raise(SystemExit(3))"
    s = run_cli(tmp_path / "run", "--scenario", "smoke", "--samples", "50",
                "--controller-cmd", crash, expect_code=2)     # failed: never started
    rec = s["nodes"]["audit_recorder"]
    assert rec["exit_code"] == 0 and rec["stopped_by"] == "SIGINT", s["nodes"]
    assert "recorder_drain" not in s
    bag = tmp_path / "run" / "bag"
    if (bag / "audit_chain.jsonl").exists():   # the recorder got as far as creating its bag
        anchored = cli("verify", str(bag), "--expect-head", s["audit_chain_head"])
        assert anchored.returncode == 0, anchored.stdout
    else:                                      # stopped during its start-up: said, not hidden
        assert s["audit_chain_head"] is None and "cannot read the chain" in s["audit_chain_error"], s
