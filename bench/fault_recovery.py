"""The fault matrix as a benchmark: per fault, what the plant applied and how fast the loop recovered.

    python bench/fault_recovery.py --json OUT [--samples 80] [--only NAME ...]

Runs the no-fault baseline and every fault of glyco_guard/fault_matrix.py in the same session
(each a full `glyco-guard run` over ROS 2) and prints, per fault: fault, uncertified_applied,
recovery_samples, missed_steps, fallback_samples, max_q_glc_excess, completed, status, wall_s, and
for the recorded lines summary_true (summary.json checked against the bag read back by rosbags).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from glyco_guard.fault_matrix import FAULTS, run_fault  # noqa: E402

COLUMNS = ("fault", "uncertified_applied", "recovery_samples", "missed_steps", "fallback_samples",
           "max_q_glc_excess", "completed", "status", "summary_true", "wall_s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--samples", type=int, default=80)
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args()
    names = ["baseline"] + [n for n in FAULTS if n != "baseline" and (not args.only or n in args.only)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        print(" | ".join(COLUMNS))
        for name in names:
            r = run_fault(FAULTS[name], Path(tmp) / name, samples=args.samples)
            rows.append(r)
            print(" | ".join(str(r[c]) for c in COLUMNS), flush=True)
    Path(args.json).write_text(json.dumps({"samples": args.samples, "faults": rows}, indent=2) + "\n")
    ok = all(r["uncertified_applied"] == 0 and r["status"] in r["expected_status"]
             and r["summary_true"] is not False for r in rows)
    print(f"{'all faults handled' if ok else 'SOME FAULTS NOT HANDLED'}; wrote {args.json}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
