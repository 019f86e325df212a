"""Two hosts, real DDS over a real link: the plant, controller, recorder and supervisor in one
network namespace (`glyco-guard run --nodes ...`), the filter and adaptor in another (`glyco-guard
serve`), joined by veth (glyco_guard/testkit/netlab.py: private 10.x addresses, a private /dev/shm per host so
no data can bypass the link, everything deleted in a finally).

Needs root (ip netns). Not root: the tests FAIL with that reason (they are part of CI, which runs as
root); there is no switch to skip them.
"""
from __future__ import annotations

import csv
import json
import os
import re
import signal
import time
from pathlib import Path

import pytest
import yaml

from glyco_guard.run import multihost
from glyco_guard.testkit import netlab
from glyco_guard.run.record import RunRecord
from glyco_guard.run.sample_log import SampleLog
from ros_fixtures import HELPERS, domain

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)

SAMPLES = 120
COMMON = ["--scenario", "smoke", "--samples", str(SAMPLES), "--config", str(HELPERS / "repeatable.yaml"),
          "--quiet"]


@pytest.fixture
def _root():
    if os.geteuid() != 0:
        pytest.fail("test_multihost needs root (ip netns, veth); run as root as CI does", pytrace=False)


def _rows(path: Path) -> list[dict]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _bag_measurements(bag: Path) -> int:
    from audit_recorder.hashchain import observe
    try:
        return sum(1 for o in observe(bag) if o.topic == "/perfusion/measurement")
    except (OSError, ValueError):
        return 0


def _where(tmp_path: Path, run, timeout: float = 120.0) -> dict:
    """While the run runs: the network namespace of each node process (from both pids.json)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and run.poll() is None:
        try:
            pids = {**json.loads((tmp_path / "host_b" / "pids.json").read_text()),
                    **json.loads((tmp_path / "host_a" / "pids.json").read_text())}
        except (OSError, ValueError):
            pids = {}
        if {"safety_filter", "margin_adaptor", "perfusion_sim", "controller", "audit_recorder"} <= set(pids):
            return {n: netlab.netns_of(p) for n, p in pids.items()}
        time.sleep(0.2)
    return {}


def _remote_diagnostics_stamps(bag: Path, node: str = "safety_filter") -> list[float]:
    """Header stamps (s) of the /diagnostics arrays `node` published (its ROS time)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    out = []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic == "/diagnostics"]
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if any(st.name.startswith(f"{node}:") for st in msg.status):
                out.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
    return out


def _assert_crossed_the_link(where: dict, s: dict, lab: netlab.Lab) -> None:
    """The filter and adaptor really ran in the other namespace, the plant in this one."""
    assert where.get("safety_filter") == where.get("margin_adaptor") == lab.b.netns, where
    assert where.get("perfusion_sim") == where.get("controller") == lab.a.netns, where
    assert s["hosts"]["remote_nodes"] == ["safety_filter", "margin_adaptor"]


@pytest.mark.usefixtures("_root")
def test_two_hosts_equal_the_inprocess_loop_and_the_bag_is_complete(tmp_path):
    """Multicast discovery (subnet) across the veth: bit-for-bit the in-process loop. Both hosts
    serve a live view: host a's reads the bag its recorder writes, host b's (no recorder) DDS."""
    where = {}
    with domain() as did, netlab.veth_pair() as lab:
        res = netlab.two_host_run(lab, tmp_path, did, COMMON, discovery="subnet",
                                  during=lambda run: where.update(_where(tmp_path, run)),
                                  run_extra=["--compare-inprocess", "--wait-remote", "120",
                                             "--live", "0"],
                                  serve_extra=["--live", "0"], timeout=400)
        log = res["run_log"].read_text(errors="replace")[-3000:]
        assert res["run_code"] == 0, log
        s = res["run"]
        _assert_crossed_the_link(where, s, lab)
        assert s["status"] == "ok", (s["errors"], s["warnings"])
        assert s["samples"] == SAMPLES and s["equivalence_samples"] == SAMPLES
        assert s["equivalence_max_abs_diff"] <= 1e-9, s["equivalence_by_signal"]
        assert s["outages"] == [] and s["missed_steps"] == 0
        # the bag holds every per-sample message the graph published, none lost before recording
        assert s["recorder_drain"]["ok"] and not s["recorder_drain"]["missing"], s["recorder_drain"]
        assert all(n == SAMPLES + 1 for n in s["recorder_drain"]["recorded"].values()), s["recorder_drain"]
        assert s["recorder_lost_before_recording"]["total"] == 0
        assert s["link_delay_ms"]["u_applied"]["count"] == SAMPLES + 1
        # lockstep: host b's ROS time is host a's /clock (plant time, 5 min per sample), not its wall clock
        stamps = _remote_diagnostics_stamps(tmp_path / "host_a" / "bag")
        assert stamps and all(0 <= t <= (SAMPLES + 1) * 300.0 for t in stamps), stamps[:5]
        assert max(stamps) >= 0.5 * SAMPLES * 300.0, stamps[-5:]
    # stopped by SIGINT: 130 (glyco_ros/exit_codes.py); the status says how it went
    assert res["serve_code"] == 130 and res["serve"]["status"] == "ok", res["serve_log"].read_text()[-2000:]
    assert res["serve"]["stopped_by"] == "SIGINT"
    for side, source in (("run", "bag"), ("serve", "dds")):
        view = res[side]["live_view"]
        assert view and view["source"] == source and view["errors"] == [], (side, view)


OUTAGE_S = 30.0
CUT_AT = 30          # measurements in the bag when the link is cut


@pytest.mark.usefixtures("_root")
def test_link_down_30s_fallback_then_back_in_step(tmp_path):
    """Unicast-only discovery (peers) over a switch that drops multicast; the link is cut for 30 s."""
    cut, where = {}, {}

    def during(run):
        where.update(_where(tmp_path, run))
        bag = tmp_path / "host_a" / "bag"
        deadline = time.monotonic() + 240
        while _bag_measurements(bag) < CUT_AT and run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert run.poll() is None, "the run ended before the link was cut"
        cut["at_bag"] = _bag_measurements(bag)
        lab.link_down()
        t0 = time.monotonic()
        time.sleep(OUTAGE_S)
        lab.link_up()
        cut["down_s"] = time.monotonic() - t0

    with domain() as did, netlab.veth_pair(multicast=False) as lab:
        res = netlab.two_host_run(lab, tmp_path, did, COMMON, discovery="peers", during=during,
                                  run_extra=["--wait-remote", "120"], timeout=400)
        log = res["run_log"].read_text(errors="replace")[-3000:]
        assert res["run_code"] == 1, log                      # degraded: the outage is a warning
        s = res["run"]
        _assert_crossed_the_link(where, s, lab)
    assert s["samples"] == SAMPLES, log                       # the run completed
    assert s["status"] == "degraded" and s["uncertified_applied"] == 0
    assert len(s["outages"]) == 1, s["outages"]
    o = s["outages"][0]
    assert o["start_sample"] >= cut["at_bag"] - 2, (o, cut)
    assert OUTAGE_S - 2 <= o["seconds"] <= OUTAGE_S + 30, (o, cut)
    assert o["plant_fallbacks"] >= 3 and o["filter_statuses_missing"] >= 3, o
    assert any(w.startswith("outage: samples") for w in s["warnings"])
    rows = _rows(tmp_path / "host_a" / "trajectory.csv")
    span = [r for r in rows if o["start_sample"] <= int(r["k"]) <= o["end_sample"]]
    assert {r["input_source"] for r in span} <= {"plan", "safe", "certified"}
    assert any(r["input_source"] in ("plan", "safe") for r in span)
    after = [r for r in rows if int(r["k"]) > o["end_sample"]]
    # back in step: the plant applies the filter's answer from the first sample after the outage;
    # the filter may answer the first two with its certified plan (u_desired stale: the link's
    # reliable writers repair each topic on their own heartbeat, seconds apart), then never again
    assert len(after) >= 20 and all(r["input_source"] == "certified" for r in after), after[:3]
    assert all(r["fallback"] in ("none", "plan") for r in after[:2]), after[:2]
    assert all(r["fallback"] == "none" for r in after[2:]), after[:5]
    # the recording host lost nothing it received: every per-sample message that reached this host
    # is in the bag (the supervisor's own counts), and it holds every measurement the plant published
    d = s["recorder_drain"]
    assert d["ok"] and not d["missing"], d
    assert d["recorded"]["/perfusion/measurement"] == SAMPLES + 1
    assert s["recorder_lost_before_recording"]["by_topic"] is not None
    assert res["serve_code"] == 130                            # stopped by SIGINT


RT_SAMPLES = 40
OFFSET_S = 3600.0


@pytest.mark.usefixtures("_root")
def test_realtime_with_the_other_hosts_wall_clock_an_hour_ahead(tmp_path, monkeypatch):
    """Real time, host b's wall clock +1 h (LD_PRELOAD shim; the machine's clock untouched): the
    sequencing (sample indices, steady-clock watchdogs) does not care, and the skew is measured.
    The shared key's freshness window (glyco_ros/message_auth.py, default 600 s) is on the sender's
    wall clock, so an hour of skew needs a wider one: set for both hosts, as docs/deployment.md says."""
    monkeypatch.setenv("GLYCO_GUARD_AUTH_MAX_AGE_S", "7200")
    lib = netlab.clock_offset_library(tmp_path)
    common = ["--scenario", "smoke", "--samples", str(RT_SAMPLES), "--mode", "realtime",
              "--time-scale", "0.002", "--quiet"]           # 0.6 s per sample
    with domain() as did, netlab.veth_pair() as lab:
        res = netlab.two_host_run(lab, tmp_path, did, common, discovery="subnet",
                                  run_extra=["--wait-remote", "120"], timeout=400,
                                  serve_env={"LD_PRELOAD": str(lib), "GG_CLOCK_OFFSET_S": str(OFFSET_S)})
    log = res["run_log"].read_text(errors="replace")[-3000:]
    assert res["run_code"] in (0, 1), log     # 1 = degraded: a real-time fallback is allowed below
    s = res["run"]
    assert s["samples"] == RT_SAMPLES and s["uncertified_applied"] == 0
    assert abs(s["remote_clock_ahead_s"] - OFFSET_S) < 0.5, s["link_delay_ms"]
    certified = s["plant_inputs"]["certified"]
    assert certified >= RT_SAMPLES - 3, s["plant_inputs"]      # the filter answered in time
    assert res["serve_code"] == 130                            # stopped by SIGINT
    # host b's nodes ran with the run's parameters and host b's own paths
    p = yaml.safe_load((tmp_path / "host_b" / "params.yaml").read_text())
    assert p["/**/safety_filter"]["ros__parameters"]["mode"] == "realtime"
    assert p["/**/safety_filter"]["ros__parameters"]["wait_for_adaptor"] is False
    assert p["/**/safety_filter"]["ros__parameters"]["use_sim_time"] is False
    state = Path(p["/**/margin_adaptor"]["ros__parameters"]["state_path"])
    assert state.parent == tmp_path / "host_b" and state.is_file()
    assert not (tmp_path / "host_a" / "margin_adaptor_state.json").exists()


@pytest.mark.usefixtures("_root")
def test_serve_respawns_a_killed_filter_and_stops_on_sigterm(tmp_path):
    """SIGKILL of the filter on host b: serve restarts it, the plant falls back meanwhile, the run
    completes in step; SIGTERM then stops serve cleanly (exit 0, summary written)."""
    killed = {}

    def during(run):
        bag = tmp_path / "host_a" / "bag"
        deadline = time.monotonic() + 240
        while _bag_measurements(bag) < 25 and run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        pid = json.loads((tmp_path / "host_b" / "pids.json").read_text())["safety_filter"]
        os.kill(pid, signal.SIGKILL)
        killed["pid"] = pid

    with domain() as did, netlab.veth_pair() as lab:
        res = netlab.two_host_run(lab, tmp_path, did, COMMON, discovery="subnet", during=during,
                                  run_extra=["--wait-remote", "120"], timeout=400,
                                  serve_stop=signal.SIGTERM)
    log = res["run_log"].read_text(errors="replace")[-3000:]
    s, sv = res["run"], res["serve"]
    # the killed filter's last message can be counted by the run (its reader got it) and lost to
    # the recorder (a writer SIGKILLed mid-delivery resends nothing): the run names it and exits 1;
    # that one message of the killed writer's topics is accepted, nothing else
    lost = [re.findall(r"(/perfusion/[\w/]+): (\d+) of (\d+)", e["reason"]) for e in s["errors"]]
    assert res["run_code"] == 0 or (res["run_code"] == 1 and all(lost) and all(
        t in ("/perfusion/u_applied", "/perfusion/safety_filter/status") and int(b) - int(a) <= 1
        for found in lost for t, a, b in found)), log
    assert sv["restarts"] == {"safety_filter": 1}, sv
    assert sv["stopped_by"] == "SIGTERM" and res["serve_code"] == 143 and sv["status"] == "degraded"
    assert sv["processes"]["safety_filter#0"]["exit_code"] == -9
    assert set(sv["max_rss_mb"]) == set(sv["processes"]) | {"supervisor"}, sv["max_rss_mb"]
    assert s["samples"] == SAMPLES and s["uncertified_applied"] == 0, s
    # the samples the dead filter missed: the plant's fallback (an outage) if the new filter came
    # up after the plant's step_timeout_s, else the new filter's own (its u_desired was lost:
    # `filter_fallbacks`; `fallbacks` counts only samples the plant stepped without an answer)
    assert s["outages"] or s["fallbacks"] >= 1 or s["filter_fallbacks"] >= 1, s
    rows = _rows(tmp_path / "host_a" / "trajectory.csv")
    last = max((o["end_sample"] for o in s["outages"]), default=-1)
    assert all(r["input_source"] == "certified" for r in rows if int(r["k"]) > last)
    assert last < SAMPLES - 20, s["outages"]


@pytest.mark.usefixtures("_root")
def test_run_names_the_missing_remote_nodes(tmp_path):
    """No host b at all: the run fails after --wait-remote with one line naming what is missing.
    Without the key file it shares with host b it does not start at all, and says so."""
    import subprocess
    import sys
    from glyco_ros.message_auth import write_key_file
    from ros_fixtures import run_cli
    args = ["--scenario", "smoke", "--samples", "5", "--nodes", "perfusion_sim,controller",
            "--no-record", "--wait-remote", "8"]
    no_key = subprocess.run([sys.executable, "-m", "glyco_guard.cli", "run", "--out",
                             str(tmp_path / "nokey"), *args], capture_output=True, text=True,
                            env={k: v for k, v in os.environ.items() if k != "GLYCO_GUARD_KEY_FILE"})
    assert no_key.returncode == 64 and "--key-file PATH" in no_key.stderr, no_key.stderr   # EX_USAGE
    key = write_key_file(tmp_path / "shared.key")
    with domain() as did:
        out = tmp_path / "run"
        run_cli(out, *args, "--domain", str(did), "--key-file", str(key), expect_code=2,
                extra_env={"ROS_DOMAIN_ID": str(did)})
        text = (out / "run.log").read_text()
    assert "remote node(s) not found after 8 s: safety_filter, margin_adaptor" in text, text[-1500:]
    assert "glyco-guard serve --nodes safety_filter,margin_adaptor" in text


def test_discovery_environment():
    """What each --discovery mode sets for the nodes (pure; runs without root)."""
    base = {"ROS_STATIC_PEERS": "stray", "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}
    assert multihost.discovery_env(base, multihost.parse_discovery("localhost")) == \
        {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    peers = multihost.discovery_env({}, multihost.parse_discovery("peers:10.1.2.3,10.1.2.4"))
    assert peers["ROS_STATIC_PEERS"] == "127.0.0.1;10.1.2.3;10.1.2.4"
    assert peers["FASTRTPS_DEFAULT_PROFILES_FILE"].endswith("config/fastdds_unicast.xml")
    assert Path(peers["FASTRTPS_DEFAULT_PROFILES_FILE"]).is_file()
    own = multihost.discovery_env({"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"},
                                  multihost.parse_discovery("peers:10.1.2.3"))
    assert own["FASTRTPS_DEFAULT_PROFILES_FILE"] == "/etc/mine.xml"
    for bad in ("peers:", "multicast", "peers:no.such.host.invalid"):
        with pytest.raises(multihost.MultiHostError):
            multihost.parse_discovery(bad)
    with pytest.raises(multihost.MultiHostError, match="cannot be served"):
        multihost.parse_nodes("perfusion_sim", ("safety_filter",))
    assert multihost.parse_nodes("margin_adaptor,perfusion_sim") == ("perfusion_sim", "margin_adaptor")


def test_outages_from_what_the_supervisor_collected(tmp_path):
    """Consecutive samples without the filter's answer merge into one outage, timed from the last
    answered sample before to the first after."""
    rows = [{"measurement": k, "input_source": 0 if k < 5 or k > 8 else 3} for k in range(12)] + \
        [{"filter": k, "wall": float(k)} for k in range(12) if not 4 < k < 8]
    record = RunRecord(samples=SampleLog(tmp_path / "samples.jsonl"))
    for row in rows:
        kind = next(iter(row))
        record.samples.write(kind, row[kind], {k: v for k, v in row.items() if k != kind})
    got = multihost.outages(record)
    assert got == [{"start_sample": 4, "end_sample": 7, "samples": 4, "filter_statuses_missing": 3,
                    "plant_fallbacks": 4, "seconds": 5.0}]
