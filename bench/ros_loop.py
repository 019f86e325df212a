"""ROS 2 lockstep loop benchmark: steady CPU per sample per process against the in-process loop,
and samples/s with and without the audit recorder, for `smoke` and `paper` (issue #27).

    .venv/bin/python bench/ros_loop.py [--samples 600] [--json FILE]
    .venv/bin/python bench/ros_loop.py --baseline-tree /tmp/main_tree --json FILE   # A/B, same run
    .venv/bin/python bench/ros_loop.py --auth-ab 3 --samples 300   # message authentication's cost

Per scenario, in one run: the in-process loop of the same configuration and seed (CPU of this
process per sample, `time.process_time`), then `glyco-guard run` (every node its own process, real
DDS on localhost) with the recorder and without. Each process's CPU (utime + stime from
/proc/<pid>/stat: the supervisor and every node of DIR/pids.json) is read when the run's progress
line reports the warm-up sample and again at its last sample: steady CPU per sample, start-up left
out (imports, CasADi builds, discovery; `cpu_ms_per_sample` of summary.json includes it). The
window is glyco_guard.run.loop_cpu's (WARMUP_RULE), the same as summary.json's
`cpu_steady_ms_per_sample`, shown alongside as a cross-check; samples/s is over the same window
(sample_times.json: the filter's status arrivals at the supervisor). `--baseline-tree DIR` runs
the same ROS runs of the code in DIR, interleaved with this tree's (A B, then B A), so both columns
share the machine's load. Targets on this 2-core machine: `paper` total <= 2.5x in-process (and
<= 10.5 ms, the issue's figure for it), `smoke` with the recorder >= 150 samples/s, controller
<= 0.5 ms and supervisor <= 1.5 ms per sample.

`--auth-ab N`: N rounds of two runs back to back, with message authentication (the default) and
without (GLYCO_GUARD_AUTH=off), alternating which goes first; prints CPU ms per sample of each
node and samples/s, median over the rounds, and the difference.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from glyco_guard.experiments.scenario_loop import build_loop
from glyco_guard.params.config import load_config, scenario_file
from glyco_guard.run.loop_cpu import WARMUP_RULE, cpu_s, warmup_samples
from harness import REPO, write_json

PROGRESS = re.compile(r"^\[run\] sample (\d+)/(\d+)")
# the issue's 2.5x was written against an in-process figure of ~4.2 ms, hence its "<= ~10.5 ms":
# both are judged, as this run's in-process figure is its own
TARGETS = {"paper_cpu_ratio_vs_inprocess": 2.5, "paper_ros_cpu_ms_per_sample": 10.5,
           "smoke_samples_per_s_with_recorder": 150.0, "controller_ms_per_sample": 0.5,
           "supervisor_ms_per_sample": 1.5}


class _Marks(threading.Thread):
    """Reads the run's console; at the first progress line at or past `warm_k`, and at the line
    of the last sample, reads every process's CPU at once (the supervisor's and pids.json's)."""

    def __init__(self, proc, out: Path, warm_k: int, samples: int):
        super().__init__(daemon=True)
        self.proc, self.out, self.warm_k, self.samples = proc, out, warm_k, samples
        self.marks: dict[str, tuple[int, dict]] = {}
        self.tail: list[str] = []

    def _look(self) -> dict:
        try:
            pids = json.loads((self.out / "pids.json").read_text())
        except (OSError, ValueError):
            pids = {}
        return {n: (pid, cpu_s(pid)) for n, pid in {"supervisor": self.proc.pid, **pids}.items()}

    def run(self) -> None:
        with (self.out / "run.log").open("a") as fh:
            for line in self.proc.stdout:
                fh.write(line)
                self.tail = (self.tail + [line])[-40:]
                if not (m := PROGRESS.match(line)):
                    continue
                k = int(m.group(1))
                if k >= self.warm_k and "warm" not in self.marks:
                    self.marks["warm"] = (k, self._look())
                if k >= self.samples and "end" not in self.marks:
                    self.marks["end"] = (k, self._look())

    def steady(self) -> tuple[dict, tuple[int, int]]:
        """CPU ms per sample per process over the window, and the window (first, last sample)."""
        (k0, a), (k1, b) = self.marks["warm"], self.marks["end"]
        per = {}
        for name, (pid, c1) in b.items():
            pid0, c0 = a.get(name, (None, None))
            per[name] = round((c1 - c0) * 1e3 / (k1 - k0), 3) \
                if pid0 == pid and None not in (c0, c1) and k1 > k0 else None
        return per, (k0, k1)


def ros_run(tree: Path, scenario: str, samples: int, out: Path, record: bool, domain: int) -> dict:
    """One `glyco-guard run` of the code in `tree`: steady CPU per process, samples/s, summary."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONDONTWRITEBYTECODE="1",
               PYTHONPATH=os.pathsep.join(filter(None, [str(tree), os.environ.get("PYTHONPATH")])))
    warm_k = warmup_samples(samples)
    cmd = [sys.executable, "-m", "glyco_guard.cli", "run", "--scenario", scenario, "--samples",
           str(samples), "--out", str(out), "--domain", str(domain), "--progress-every",
           str(max(1, warm_k))] + ([] if record else ["--no-record"])
    out.mkdir(parents=True)
    proc = subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    marks = _Marks(proc, out, warm_k, samples)
    marks.start()
    code = proc.wait()
    marks.join(timeout=10)
    if code not in (0, 1) or set(marks.marks) != {"warm", "end"}:   # ok or degraded: completed
        raise RuntimeError(f"glyco-guard run failed (exit {code}) in {out}: {''.join(marks.tail)}")
    per, (k0, k1) = marks.steady()
    summary = json.loads((out / "summary.json").read_text())
    t = json.loads((out / "sample_times.json").read_text())["t"]
    k1 = min(k1, len(t) - 1)
    known = [v for v in per.values() if v is not None]
    return {"cpu_ms_per_sample_by_process": per, "cpu_ms_per_sample": round(sum(known), 3),
            "window": [k0, k1], "samples_per_s": round((k1 - k0) / (t[k1] - t[k0]), 1),
            "summary_cpu_steady_ms_per_sample_total": summary.get("cpu_steady_ms_per_sample_total"),
            "summary_cpu_ms_per_sample": summary.get("cpu_ms_per_sample"),
            "missed_steps": summary.get("missed_steps"), "status": summary.get("status")}


def inprocess_cpu(scenario: str, samples: int) -> float:
    """The in-process loop's CPU ms per sample over the same window (this process only)."""
    cfg = load_config(scenario_file(scenario))
    loop = build_loop(cfg, int(cfg.get("**", {}).get("seed", cfg["scenario"].get("seed", 0))))
    warm_k, c0 = warmup_samples(samples), None
    for k in range(samples + 1):
        if k == warm_k:
            c0 = time.process_time()
        loop.step()
    return round((time.process_time() - c0) * 1e3 / (samples + 1 - warm_k), 3)


def scenario_figures(scenario: str, samples: int, trees: dict, tmp: Path, domain: int) -> dict:
    """In-process, then the ROS runs of every tree, with and without the recorder, interleaved."""
    inproc = inprocess_cpu(scenario, samples)
    runs: dict[str, dict] = {label: {} for label in trees}
    order = list(trees)
    for i, record in enumerate((True, False)):
        for label in (order if i % 2 == 0 else order[::-1]):
            key = "with_recorder" if record else "without_recorder"
            runs[label][key] = ros_run(trees[label], scenario, samples, tmp / f"{scenario}_{label}_{key}",
                                       record, domain)
    out = {}
    for label, r in runs.items():
        rec, bare = r["with_recorder"], r["without_recorder"]
        out[label] = {
            "inprocess_cpu_ms_per_sample": inproc,
            "ros_cpu_ms_per_sample": rec["cpu_ms_per_sample"],
            "ros_cpu_ms_per_sample_by_process": rec["cpu_ms_per_sample_by_process"],
            "cpu_ratio_vs_inprocess": round(rec["cpu_ms_per_sample"] / inproc, 2),
            "ros_cpu_ms_per_sample_without_recorder": bare["cpu_ms_per_sample"],
            "ros_cpu_ms_per_sample_by_process_without_recorder": bare["cpu_ms_per_sample_by_process"],
            "samples_per_s_with_recorder": rec["samples_per_s"],
            "samples_per_s_without_recorder": bare["samples_per_s"],
            "runs": r}
    return out


def verdicts(fig: dict) -> dict:
    """The issue's targets against one tree's figures: value, target, met."""
    def one(value, target, lower_is_better=True):
        met = value is not None and (value <= target if lower_is_better else value >= target)
        return {"value": value, "target": ("<= " if lower_is_better else ">= ") + str(target), "met": met}
    by = fig["paper"]["ros_cpu_ms_per_sample_by_process"]
    return {"paper_cpu_ratio_vs_inprocess": one(fig["paper"]["cpu_ratio_vs_inprocess"], 2.5),
            "paper_ros_cpu_ms_per_sample": one(fig["paper"]["ros_cpu_ms_per_sample"], 10.5),
            "smoke_samples_per_s_with_recorder": one(fig["smoke"]["samples_per_s_with_recorder"], 150.0,
                                                     lower_is_better=False),
            "paper_controller_ms_per_sample": one(by.get("controller"), 0.5),
            "paper_supervisor_ms_per_sample": one(by.get("supervisor"), 1.5)}


def auth_ab(rounds: int, samples: int, domain: int) -> dict:
    """CPU ms per sample per node and samples/s, with and without authentication, interleaved."""
    runs = {"on": [], "off": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for label in (("on", "off") if r % 2 == 0 else ("off", "on")):
                if label == "off":
                    os.environ["GLYCO_GUARD_AUTH"] = "off"
                try:
                    res = ros_run(REPO, "smoke", samples, Path(tmp) / f"{label}{r}", False, domain)
                finally:
                    os.environ.pop("GLYCO_GUARD_AUTH", None)
                runs[label].append(dict(res["cpu_ms_per_sample_by_process"],
                                        samples_per_s=res["samples_per_s"]))
    keys = sorted(set(runs["on"][0]) & set(runs["off"][0]))
    med = {label: {k: round(float(np.median([x[k] for x in rs])), 3) for k in keys}
           for label, rs in runs.items()}
    return {"rounds": rounds, "samples": samples, "median_on": med["on"], "median_off": med["off"],
            "on_minus_off": {k: round(med["on"][k] - med["off"][k], 3) for k in keys}, "runs": runs}


def _print(label: str, fig: dict, verdict: dict | None) -> None:
    for scenario, f in fig.items():
        print(f"[{label}] {scenario}: in-process {f['inprocess_cpu_ms_per_sample']} ms/sample; over ROS "
              f"{f['ros_cpu_ms_per_sample']} ms/sample with the recorder ({f['cpu_ratio_vs_inprocess']}x), "
              f"{f['ros_cpu_ms_per_sample_without_recorder']} without; samples/s "
              f"{f['samples_per_s_with_recorder']} with the recorder, {f['samples_per_s_without_recorder']} "
              "without")
        print(f"[{label}] {scenario}: by process {f['ros_cpu_ms_per_sample_by_process']}")
    for name, v in (verdict or {}).items():
        print(f"[{label}] target {name}: {v['value']} (target {v['target']}): "
              f"{'met' if v['met'] else 'NOT met'}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=600)
    ap.add_argument("--scenarios", default="smoke,paper")
    ap.add_argument("--baseline-tree", type=Path, default=None,
                    help="also run the code in this folder, interleaved (the baseline column)")
    ap.add_argument("--domain", type=int, default=142, help="ROS_DOMAIN_ID of the runs (one at a time)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--auth-ab", type=int, default=0, metavar="N",
                    help="N rounds of with/without message authentication (see the docstring)")
    args = ap.parse_args()
    if args.auth_ab:
        result = auth_ab(args.auth_ab, args.samples, args.domain)
        for key in ("median_on", "median_off", "on_minus_off"):
            print(f"{key:14s} {result[key]}")
    else:
        trees = {"this": REPO} | ({"baseline": args.baseline_tree.resolve()} if args.baseline_tree else {})
        result = {"samples": args.samples, "window": WARMUP_RULE, "targets": TARGETS,
                  "load_1min_at_start": os.getloadavg()[0]}
        figs: dict[str, dict] = {label: {} for label in trees}
        with tempfile.TemporaryDirectory() as tmp:
            for scenario in args.scenarios.split(","):
                for label, f in scenario_figures(scenario, args.samples, trees, Path(tmp),
                                                 args.domain).items():
                    figs[label][scenario] = f
        for label, fig in figs.items():
            result[label] = fig
            if {"smoke", "paper"} <= fig.keys():
                result[f"{label}_targets_met"] = verdicts(fig)
            _print(label, fig, result.get(f"{label}_targets_met"))
        result.update(result.pop("this"))        # this tree's figures at the top level
        result["load_1min_at_end"] = os.getloadavg()[0]
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
