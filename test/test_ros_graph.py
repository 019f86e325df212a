"""The whole graph over real DDS, each node its own process (glyco-guard run)."""
import csv
import json
import sys

from ros_fixtures import REPO, run_cli
import pytest

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)


def test_lockstep_run_equals_inprocess_loop(tmp_path):
    s = run_cli(tmp_path, "--scenario", "smoke", "--samples", "220", "--compare-inprocess", "--no-record",
                "--config", str(REPO / "test" / "helpers" / "repeatable.yaml"),
                "--config", str(REPO / "test" / "helpers" / "unhurried.yaml"), "--tick-timeout", "120")
    assert s["equivalence_fallbacks"] == {"ros": 0, "inprocess": 0}
    assert s["samples"] == 220
    assert s["equivalence_samples"] == 220
    assert s["equivalence_max_abs_diff"] <= 1e-9, s["equivalence_by_signal"]
    assert s["missed_steps"] == 0 and s["bound_violations"] == 0
    assert s["events"][0]["fired_at_sample"] == 200          # the scenario event, exactly on time
    with (tmp_path / "trajectory.csv").open() as fh:
        ks = [int(row["k"]) for row in csv.DictReader(fh)]
    assert ks == list(range(220))                             # nothing lost, duplicated, reordered
    for name, node in s["nodes"].items():
        assert node["exit_code"] == 0, (name, node)
        assert node["peak_rss_mb"] < 300, (name, node)
    assert set(s["max_rss_mb"]) == set(s["nodes"]) | {"supervisor"}, s["max_rss_mb"]
    assert 0 < s["max_rss_mb"]["supervisor"] < 300, s["max_rss_mb"]


def test_the_mismatch_monitor_alarms_on_the_cut_over_dds_as_in_process(tmp_path):
    """monitor.signal mismatch: the adaptor node reads the estimate from the filter's status; the run
    equals the in-process loop, whose alarm (and re-learning) comes after the cut at sample 200."""
    helpers = REPO / "test" / "helpers"
    s = run_cli(tmp_path, "--scenario", "smoke", "--compare-inprocess", "--no-record",
                "--config", str(helpers / "repeatable.yaml"), "--config", str(helpers / "unhurried.yaml"),
                "--config", str(helpers / "mismatch_monitor.yaml"), "--tick-timeout", "120")
    assert s["samples"] == 260 and s["equivalence_samples"] == 260
    assert s["equivalence_fallbacks"] == {"ros": 0, "inprocess": 0}
    assert s["equivalence_max_abs_diff"] <= 1e-9, s["equivalence_by_signal"]
    state = json.loads((tmp_path / "margin_adaptor_state.json").read_text())["state"]
    windows = state["history"]["windows"]
    assert windows and all(w["S_monitor"] > 0 for w in windows)
    alarms = [w["sample"] for w in windows if w["triggered"]]
    assert len(alarms) == 1 and 200 < alarms[0] <= 250, alarms
    assert state["counts"]["rejected_signal"] == 0


def test_swapped_controller_runs_and_every_input_is_certified(tmp_path):
    cmd = f"{sys.executable} {REPO / 'test' / 'helpers' / 'pi_controller.py'}"
    s = run_cli(tmp_path, "--scenario", "smoke", "--samples", "120", "--no-record",
                "--controller-cmd", cmd, "--controller-remap", "my_command:=u_desired")
    assert s["samples"] == 120 and s["missed_steps"] == 0
    assert s["fallbacks"] == 0 and s["bound_violations"] == 0
    with (tmp_path / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    # our P law would give exactly 0.857*(1+nu)+0.08*e; the PI law's inputs differ from it
    assert len({round(float(r["u_desired"]), 6) for r in rows}) > 50
    assert all(r["fallback"] == "none" for r in rows)


def test_realtime_mode_steps_on_the_wall_clock(tmp_path):
    # 5 min x 0.0003 = 90 ms per sample: the plant steps on its steady timer, nobody waits
    # exit 1 (degraded) allowed: a real-time run may still start on a fallback (issue #25 item 4)
    s = run_cli(tmp_path, "--scenario", "smoke", "--mode", "realtime", "--time-scale", "0.0003",
                "--samples", "40", "--no-record")
    # nobody waits in real time: a sample the filter did not answer in time (a slow first solve on a
    # fresh machine) is missing and counted, not waited for
    assert s["mode"] == "realtime" and s["samples"] + s["filter_statuses_missing"] == 40, s
    assert s["filter_statuses_missing"] <= 4, s
    assert s["bound_violations"] == 0
    t = json.loads((tmp_path / "sample_times.json").read_text())["t"]
    gaps = [b - a for a, b in zip(t, t[1:])]
    assert sorted(gaps)[len(gaps) // 2] >= 0.08      # paced by the plant's clock, not by lockstep


def test_a_dead_node_is_named_and_fails_the_run(tmp_path):
    crash = f"{sys.executable} -c raise(SystemExit(3))"
    s = run_cli(tmp_path, "--scenario", "smoke", "--samples", "50", "--no-record",
                "--controller-cmd", crash, expect_code=2)     # failed: never started
    log = (tmp_path / "run.log").read_text()
    assert "node controller exited during start-up with code 3" in log, log[-2000:]
    assert s["samples"] == 0
    assert all(n["exit_code"] == 0 for name, n in s["nodes"].items() if name != "controller")
