"""ROS 2 lockstep loop benchmark: samples/s, ROS overhead per sample, peak RSS per node.

Runs `glyco-guard run --scenario smoke` (every node its own process, real DDS on localhost, no
recorder) and, in the same run, the in-process loop of the same configuration and seed, timing every
sample of both. Overhead per sample = ROS wall time of sample k (steady-clock arrival of the filter's
status at the supervisor, differenced) minus the in-process time of sample k. Targets: median
overhead <= 10 ms, >= 30 samples/s, every node <= 300 MB.

    .venv/bin/python bench/ros_loop.py [--samples 500] [--json FILE]
    .venv/bin/python bench/ros_loop.py --auth-ab 3 --samples 300   # message authentication's cost

`--auth-ab N`: N rounds of two runs back to back, with message authentication (the default) and
without (GLYCO_GUARD_AUTH=off), alternating which goes first; prints CPU ms per sample of each
node and samples/s, median over the rounds, and the difference.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from harness import REPO, write_json

from glyco_guard.params.config import load_config, scenario_file
from glyco_guard.experiments.scenario_loop import build_loop


def ros_run(samples: int, out: Path, record: bool, auth: bool = True) -> tuple[dict, np.ndarray]:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.pop("GLYCO_GUARD_AUTH", None)
    if not auth:
        env["GLYCO_GUARD_AUTH"] = "off"
    cmd = [sys.executable, "-m", "glyco_guard.cli", "run", "--scenario", "smoke", "--samples",
           str(samples), "--out", str(out), "--quiet"] + ([] if record else ["--no-record"])
    code = subprocess.run(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL).returncode
    if code not in (0, 1):        # ok or degraded: the run completed (glyco_ros/exit_codes.py)
        raise RuntimeError(f"glyco-guard run failed (exit {code}) into {out}")
    summary = json.loads((out / "summary.json").read_text())
    t = np.array(json.loads((out / "sample_times.json").read_text())["t"])
    return summary, np.diff(t) * 1e3


def inprocess_times(samples: int) -> np.ndarray:
    cfg = load_config(scenario_file("smoke"))
    loop = build_loop(cfg, int(cfg["scenario"].get("seed", 0)))
    times = []
    for _ in range(samples):
        t0 = time.perf_counter()
        loop.step()
        times.append((time.perf_counter() - t0) * 1e3)
    return np.array(times)


def auth_ab(rounds: int, samples: int) -> dict:
    """CPU ms per sample per node and samples/s, with and without authentication, interleaved."""
    runs = {"on": [], "off": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for label in (("on", "off") if r % 2 == 0 else ("off", "on")):
                summary, _ = ros_run(samples, Path(tmp) / f"{label}{r}", record=False, auth=label == "on")
                assert summary["message_auth"].startswith("on" if label == "on" else "OFF")
                runs[label].append(dict(summary["cpu_ms_per_sample"], samples_per_s=summary["samples_per_s"]))
    keys = sorted(set(runs["on"][0]) & set(runs["off"][0]))
    med = {label: {k: round(float(np.median([x[k] for x in rs])), 3) for k in keys}
           for label, rs in runs.items()}
    return {"rounds": rounds, "samples": samples, "median_on": med["on"], "median_off": med["off"],
            "on_minus_off": {k: round(med["on"][k] - med["off"][k], 3) for k in keys},
            "runs": runs}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--json", default=None)
    ap.add_argument("--auth-ab", type=int, default=0, metavar="N",
                    help="N rounds of with/without message authentication (see the docstring)")
    args = ap.parse_args()
    if args.auth_ab:
        result = auth_ab(args.auth_ab, args.samples)
        for key in ("median_on", "median_off", "on_minus_off"):
            print(f"{key:14s} {result[key]}")
        write_json(args.json, result)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        summary, ros_ms = ros_run(args.samples, Path(tmp) / "ros", record=False)
    inproc_ms = inprocess_times(args.samples)
    n = min(len(ros_ms), len(inproc_ms) - 1)
    overhead = ros_ms[:n] - inproc_ms[1:n + 1]      # ros_ms[i] is the time of sample i+1
    result = {
        "samples": summary["samples"],
        "samples_per_s": round(1e3 / float(np.mean(ros_ms)), 1),
        "ros_ms_per_sample_median": round(float(np.median(ros_ms)), 3),
        "ros_ms_per_sample_p95": round(float(np.percentile(ros_ms, 95)), 3),
        "inprocess_ms_per_sample_median": round(float(np.median(inproc_ms)), 3),
        "inprocess_ms_per_sample_p95": round(float(np.percentile(inproc_ms, 95)), 3),
        "overhead_ms_median": round(float(np.median(overhead)), 3),
        "overhead_ms_p95": round(float(np.percentile(overhead, 95)), 3),
        "peak_rss_mb": summary["peak_rss_mb"],
        "missed_steps": summary["missed_steps"],
        "targets": {"overhead_ms_median": "<= 10", "samples_per_s": ">= 30", "peak_rss_mb": "<= 300"},
    }
    result["meets_targets"] = bool(result["overhead_ms_median"] <= 10 and result["samples_per_s"] >= 30
                                   and all(v is not None and v <= 300
                                           for v in result["peak_rss_mb"].values()))
    for key, value in result.items():
        print(f"{key:32s} {value}")
    write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
