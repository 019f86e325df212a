"""`glyco-guard --help` wall time against the interpreter's own start, in the same run.

    .venv/bin/python bench/cli_startup.py [--repeat 15] [--json FILE]

Baseline: `python -c pass` (the floor no CLI can go below). Target (issue #13): `--help` < 0.5 s.
Each round runs both, interleaved, so machine load hits them alike; medians and p90 are printed.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from harness import write_json

REPO = Path(__file__).resolve().parents[1]
GLYCO_GUARD = Path(sys.executable).with_name("glyco-guard")


def wall(argv: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    cases = {"python -c pass": [sys.executable, "-c", "pass"],
             "glyco-guard --help": [str(GLYCO_GUARD), "--help"],
             "glyco-guard run --help": [str(GLYCO_GUARD), "run", "--help"]}
    times = {k: [] for k in cases}
    for _ in range(args.repeat):
        for name, argv in cases.items():
            times[name].append(wall(argv))
    out = {"repeat": args.repeat, "load_average": os.getloadavg(), "target_help_s": 0.5}
    for name, t in times.items():
        out[name] = {"median_s": round(float(np.median(t)), 3), "p90_s": round(float(np.percentile(t, 90)), 3)}
        print(f"{name:28s} median {out[name]['median_s']:.3f} s   p90 {out[name]['p90_s']:.3f} s")
    out["help_minus_interpreter_s"] = round(out["glyco-guard --help"]["median_s"] - out["python -c pass"]["median_s"], 3)
    out["meets_target"] = out["glyco-guard --help"]["median_s"] < 0.5
    print(f"--help above the bare interpreter: {out['help_minus_interpreter_s']:.3f} s; "
          f"target < 0.5 s: {'met' if out['meets_target'] else 'NOT met'} (load {out['load_average'][0]:.1f})")
    write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
