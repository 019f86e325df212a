"""Are two runs the same behaviour? Compares summary.json (every number and string except what
depends on the machine: wall times, latencies, memory, paths, domain, pids, hashes of bags that hold
wall-clock stamps) and, when both have it, trajectory.csv (max |Δ| per column).

    python scripts/compare_runs.py RUN_A RUN_B [--tol 1e-9]

Exit 0 when equal within --tol, 1 otherwise; prints every difference. Used to show that a
refactoring (issue #13) changed no result: the in-process `paper` experiment and a lockstep run.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from pathlib import Path

VOLATILE = re.compile(r"(^|\.)(wall_s|analysis_s|samples_per_s|link_delay_ms|peak_rss_mb|max_rss_mb|nodes|"
                      r"pids?|bags?|"
                      r"ros_domain_id|command|python|recorder|recorder_drain|audit_chain_head|"
                      r"audit_chain_records|out|output_dir|log_dir|started_at|finished_at|sample_times|"
                      r"cpu_startup_s|rss_mb_at_window_end|\w*_ms\w*|\w*_time\w*|elapsed\w*)(\.|\[|$)")


def flatten(value, prefix: str = "") -> dict:
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(value, list):
        out = {}
        for i, v in enumerate(value):
            out.update(flatten(v, f"{prefix}[{i}]"))
        return out
    return {prefix: value}


def same(a, b, tol: float) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        if math.isnan(a) and math.isnan(b):
            return True
        return abs(a - b) <= tol * max(1.0, abs(a), abs(b))
    return a == b


def compare_summaries(a: Path, b: Path, tol: float) -> list[str]:
    fa, fb = (flatten(json.loads(p.read_text())) for p in (a, b))
    diffs = []
    for key in sorted(set(fa) | set(fb)):
        if VOLATILE.search(key):
            continue
        if key not in fa or key not in fb:
            diffs.append(f"summary {key}: only in {'B' if key not in fa else 'A'}")
        elif not same(fa[key], fb[key], tol):
            diffs.append(f"summary {key}: {fa[key]!r} != {fb[key]!r}")
    return diffs


def compare_trajectories(a: Path, b: Path, tol: float) -> tuple[list[str], float, int]:
    rows = [list(csv.DictReader(p.open())) for p in (a, b)]
    if len(rows[0]) != len(rows[1]):
        return [f"trajectory: {len(rows[0])} vs {len(rows[1])} rows"], math.nan, 0
    worst, diffs = 0.0, []
    for col in rows[0][0]:
        if VOLATILE.search(col):
            continue
        try:
            d = max(abs(float(x[col]) - float(y[col])) for x, y in zip(*rows))
        except ValueError:                    # a label column (fallback, phase, input_source)
            n_diff = sum(x[col] != y[col] for x, y in zip(*rows))
            if n_diff:
                diffs.append(f"trajectory {col}: {n_diff} rows differ")
            continue
        worst = max(worst, d)
        if d > tol:
            diffs.append(f"trajectory {col}: max |Δ| = {d:.3g}")
    return diffs, worst, len(rows[0])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--tol", type=float, default=1e-9, help="relative tolerance for numbers")
    args = ap.parse_args(argv)
    diffs = compare_summaries(args.a / "summary.json", args.b / "summary.json", args.tol)
    line = "summary.json: equal" if not diffs else f"summary.json: {len(diffs)} difference(s)"
    if (args.a / "trajectory.csv").exists() and (args.b / "trajectory.csv").exists():
        tdiffs, worst, n = compare_trajectories(args.a / "trajectory.csv", args.b / "trajectory.csv", args.tol)
        diffs += tdiffs
        line += f"; trajectory.csv: {n} rows, max |Δ| = {worst:.3g}"
    for d in diffs:
        print(d)
    print(f"{args.a} vs {args.b}: {line}")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
