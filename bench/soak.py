"""Soak: does any process of a long lockstep run grow with the samples? MB per 1000 samples each.

    .venv/bin/python bench/soak.py --samples 50000 --json docs/results/soak/50000.json
    .venv/bin/python bench/soak.py --samples 4000 --baseline-tree /tmp/before    # A/B, same run

Runs `glyco-guard run --scenario smoke --samples N` (lockstep, every node its own process, the
audit recorder on; the smoke scenario lengthened, or another via --scenario/--config) and samples
every process's resident set (VmRSS from /proc: the supervisor and each node in DIR/pids.json,
re-read so a restarted node is followed) every --interval seconds, against the sample the run's
progress line last reported, until the last sample. Per process: `mb_per_1000_samples` = the slope
of a least-squares line of RSS over samples on the steady part (after the first --warmup fraction:
imports, DDS discovery and the first solves are start-up, not growth), with its 95 % CI (RSS moves in allocator steps, so
the residuals are correlated and the CI is optimistic; the slope over the steady part is the
figure). Also the loop rate (samples/s) per decile of the run, from DIR/sample_times.json (the
filter's status arrivals at the supervisor), and summary.json's `max_rss_mb`.
Target: <= 0.5 MB per 1000 samples for every process.

--baseline-tree DIR runs the same soak first on the code in DIR (e.g. `git worktree add` or
`git archive` of the commit before), so the two columns come from the same machine and load.
50,000 samples take ~20 min at ~45 samples/s on an idle 2-core machine.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TARGET_MB_PER_1000 = 0.5
PROGRESS = re.compile(r"^\[run\] sample (\d+)/(\d+)")


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        pass
    return None


class _Progress(threading.Thread):
    """Reads the run's console: the last sample its progress line reported, and the log's tail."""

    def __init__(self, stream, log: Path):
        super().__init__(daemon=True)
        self.stream, self.log, self.sample, self.tail = stream, log, 0, []

    def run(self) -> None:
        with self.log.open("a") as fh:
            for line in self.stream:
                fh.write(line)
                fh.flush()
                self.tail = (self.tail + [line])[-40:]
                if m := PROGRESS.match(line):
                    self.sample = int(m.group(1))


def fit(points: list[tuple[int, float]], warmup: float, samples: int) -> dict:
    """MB per 1000 samples: least squares over the points past the warm-up, with a 95 % CI."""
    x = np.array([k for k, _ in points if k >= warmup * samples], dtype=float)
    y = np.array([mb for k, mb in points if k >= warmup * samples], dtype=float)
    # the shape (a ramp that levels off, a sawtooth, a line): the median RSS in each tenth
    by_decile = [round(float(np.median([mb for k, mb in points if i * samples / 10 <= k <
                                        (i + 1) * samples / 10] or [math.nan])), 1) for i in range(10)]
    if len(x) < 3 or np.ptp(x) == 0:
        return {"mb_per_1000_samples": None, "ci95": None, "points": int(len(x)),
                "rss_mb_by_decile": by_decile}
    slope, icept = np.polyfit(x, y, 1)
    res = y - (slope * x + icept)
    se = math.sqrt(float(res @ res) / (len(x) - 2) / float(((x - x.mean()) ** 2).sum()))
    return {"mb_per_1000_samples": round(slope * 1e3, 4),
            "ci95": [round((slope - 1.96 * se) * 1e3, 4), round((slope + 1.96 * se) * 1e3, 4)],
            "points": int(len(x)), "rss_mb_first": round(float(y[0]), 1),
            "rss_mb_last": round(float(y[-1]), 1), "rss_mb_max": round(float(y.max()), 1),
            "rss_mb_by_decile": by_decile}


def decile_rates(out: Path) -> list[float | None]:
    """Samples/s in each tenth of the run (by sample index), from the filter status arrivals."""
    try:
        t = json.loads((out / "sample_times.json").read_text())["t"]
    except (OSError, ValueError, KeyError):
        return []
    rates = []
    for part in np.array_split(np.asarray(t, dtype=float), 10):
        rates.append(round(float((len(part) - 1) / (part[-1] - part[0])), 2)
                     if len(part) > 1 and part[-1] > part[0] else None)
    return rates


def soak(tree: Path, out: Path, args) -> dict:
    """One run of the code in `tree`, sampled; the figures of every process."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONDONTWRITEBYTECODE="1",
               PYTHONPATH=os.pathsep.join(filter(None, [str(tree), os.environ.get("PYTHONPATH")])))
    if args.domain is None:
        env.pop("ROS_DOMAIN_ID", None)      # the run takes a free one
    cmd = [sys.executable, "-m", "glyco_guard.cli", "run", "--scenario", args.scenario,
           "--samples", str(args.samples), "--out", str(out), "--progress-every", str(args.every),
           *(a for c in args.config for a in ("--config", c)),
           *(["--domain", str(args.domain)] if args.domain is not None else [])]
    out.mkdir(parents=True)
    proc = subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    progress = _Progress(proc.stdout, out / "run.log")
    progress.start()
    series: dict[str, list[tuple[int, float]]] = {}
    t0 = time.monotonic()
    try:
        while proc.poll() is None:
            if time.monotonic() - t0 > args.timeout:
                raise RuntimeError(f"soak run still going after {args.timeout} s")
            k = progress.sample
            try:
                pids = json.loads((out / "pids.json").read_text())
            except (OSError, ValueError):
                pids = {}
            for name, pid in {"supervisor": proc.pid, **pids}.items():
                mb = _rss_mb(pid)
                # from the first progress line to the last sample: not the end-of-run work
                # (the summary, the bag's close), which is a peak (max_rss_mb), not growth
                if mb is not None and 0 < k < args.samples:
                    series.setdefault(name, []).append((k, mb))
            time.sleep(args.interval)
    finally:
        if proc.poll() is None:
            proc.terminate()
        proc.wait(60)
        progress.join(5)
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        raise RuntimeError(f"the run wrote no summary.json (exit {proc.returncode}):\n"
                           f"{''.join(progress.tail)}") from None
    return {"tree": str(tree), "status": summary["status"], "samples": summary["samples"],
            "wall_s": summary["wall_s"], "samples_per_s": summary["samples_per_s"],
            "samples_per_s_by_decile": decile_rates(out),
            "max_rss_mb": summary.get("max_rss_mb", summary.get("peak_rss_mb")),
            "processes": {name: fit(points, args.warmup, args.samples)
                          for name, points in sorted(series.items())}}


def _slope(fig: dict, name: str) -> str:
    f = fig["processes"].get(name, {})
    if f.get("mb_per_1000_samples") is None:
        return "-"
    lo, hi = f["ci95"]
    return f"{f['mb_per_1000_samples']:+.3f} [{lo:+.3f}, {hi:+.3f}]"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=50000)
    ap.add_argument("--scenario", default="smoke")
    ap.add_argument("--config", action="append", default=[], help="extra parameter file(s)")
    ap.add_argument("--domain", type=int, default=None, help="ROS_DOMAIN_ID (default: a free one)")
    ap.add_argument("--interval", type=float, default=1.0, help="seconds between RSS samples")
    ap.add_argument("--every", type=int, default=50, help="the run's --progress-every")
    ap.add_argument("--warmup", type=float, default=0.1, help="fraction of the run left out of the fit")
    ap.add_argument("--timeout", type=float, default=4 * 3600.0)
    ap.add_argument("--baseline-tree", type=Path, default=None,
                    help="also soak the code in this folder first (the baseline column)")
    ap.add_argument("--dir", default=tempfile.gettempdir(),
                    help="where the runs go (their bags are large; never the work tree)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    load_before = round(os.getloadavg()[0], 2)
    with tempfile.TemporaryDirectory(dir=args.dir, prefix="soak_") as tmp:
        runs = {}
        if args.baseline_tree is not None:
            runs["baseline"] = soak(args.baseline_tree.resolve(), Path(tmp) / "baseline", args)
        runs["this_tree"] = soak(REPO, Path(tmp) / "this_tree", args)
    names = sorted({n for r in runs.values() for n in r["processes"]})
    print(f"soak: {args.samples} lockstep samples of '{args.scenario}' with the recorder; "
          f"MB per 1000 samples [95 % CI] past the first {args.warmup:.0%} (target <= "
          f"{TARGET_MB_PER_1000}); load before {load_before}")
    print(f"{'process':16s}" + "".join(f"{k:>32s}" for k in runs))
    for name in names:
        print(f"{name:16s}" + "".join(f"{_slope(r, name):>32s}" for r in runs.values()))
    for key, r in runs.items():
        print(f"{key}: {r['status']}, {r['samples']} samples in {r['wall_s']} s; samples/s by decile "
              f"{r['samples_per_s_by_decile']}; max_rss_mb {r['max_rss_mb']}")
    mine = runs["this_tree"]["processes"]
    met = all(f["mb_per_1000_samples"] is not None and f["mb_per_1000_samples"] <= TARGET_MB_PER_1000
              for f in mine.values())
    figures = {"command": " ".join(sys.argv), "samples": args.samples, "scenario": args.scenario,
               "load_average_1min_before": load_before, "target_mb_per_1000_samples": TARGET_MB_PER_1000,
               "mb_per_1000_samples": {n: f["mb_per_1000_samples"] for n, f in mine.items()},
               "met": met, "runs": runs}
    print(f"target met: {met}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
