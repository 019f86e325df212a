"""The whole graph over real DDS, each node its own process (glyco-guard run)."""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

from glyco_guard.process_supervision import Child

REPO = Path(__file__).resolve().parents[1]


def _run(out: Path, *extra: str, timeout: float = 240.0) -> dict:
    """`glyco-guard run` as a supervised child: on a hang it is stopped (SIGINT first, so it stops
    its own nodes), never left behind."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    out.mkdir(parents=True, exist_ok=True)
    run = Child([sys.executable, "-m", "glyco_guard.cli", "run", "--out", str(out), "--quiet", *extra],
                env=env, log_path=out / "run.log", cwd=REPO)
    try:
        code = run.wait(timeout)
    except subprocess.TimeoutExpired:
        run.stop(timeout=20)
        raise AssertionError(f"glyco-guard run hung:\n{run.log_text()[-3000:]}")
    finally:
        run.stop(timeout=20)
    assert code == 0, run.log_text()[-3000:]
    return json.loads((out / "summary.json").read_text())


def test_lockstep_run_equals_inprocess_loop(tmp_path):
    s = _run(tmp_path, "--scenario", "smoke", "--samples", "220", "--compare-inprocess", "--no-record",
             "--config", str(REPO / "test" / "helpers" / "repeatable.yaml"))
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


def test_swapped_controller_runs_and_every_input_is_certified(tmp_path):
    cmd = f"{sys.executable} {REPO / 'test' / 'helpers' / 'pi_controller.py'}"
    s = _run(tmp_path, "--scenario", "smoke", "--samples", "120", "--no-record",
             "--controller-cmd", cmd, "--controller-remap", "my_command:=u_desired")
    assert s["samples"] == 120 and s["missed_steps"] == 0
    assert s["fallbacks"] == 0 and s["bound_violations"] == 0
    with (tmp_path / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    # our P law would give exactly 0.857*(1+nu)+0.08*e; the PI law's inputs differ from it
    assert len({round(float(r["u_desired"]), 6) for r in rows}) > 50
    assert all(r["fallback"] == "none" for r in rows)
