"""The fault matrix as a benchmark: per fault, what the plant applied and how fast the loop recovered.

    python bench/fault_recovery.py --json OUT [--samples 80] [--only NAME ...]

Runs the no-fault baseline and every fault of glyco_guard/testkit/fault_matrix.py in the same session
(each a full `glyco-guard run` over ROS 2) and prints, per fault: fault, uncertified_applied,
recovery_samples, missed_steps, fallback_samples, max_q_glc_excess, completed, status, wall_s,
loop_rate_sps (samples/s from sample FAULT_AT on), max_rss_mb (the largest process's peak RSS, the
supervisor included; bound 300 MB) and bag_ok (every real message in the bag or its loss named;
'-' for lines without the recorder) and summary_true (summary.json checked against the bag read back
by rosbags) and stale_answers (samples decided on a stale answer of the controller, summary.json
`controller`). Then the loop rate of every line against the baseline's, in
this same run (issue #24: a 1 kHz flood must leave the loop at least half its rate).

The baseline line runs without the recorder and its rate is measured from sample 40 to its end (20
samples with --samples 60);
the flood line records and is measured over 180. Its target is therefore judged against the same
line without the intruder (`flood_1khz_no_flood`: recorder, samples and window as the flood's), run
just before it: the recorder's own cost and a short window are not the flood's.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

from glyco_guard.testkit.fault_matrix import FAULTS, run_fault

MATCHED = "flood_1khz_no_flood"   # the flood line without the intruder: the flood's own baseline
COLUMNS = ("fault", "uncertified_applied", "recovery_samples", "missed_steps", "fallback_samples",
           "max_q_glc_excess", "completed", "status", "wall_s", "loop_rate_sps", "max_rss_mb",
           "bag_ok", "summary_true", "stale_answers")


def _cell(r: dict, column: str):
    if column == "max_rss_mb":
        return max((v for v in (r.get("max_rss_mb") or {}).values() if v is not None), default=None)
    if column == "bag_ok":
        return "-" if r.get("bag_check") is None else r["bag_check"].get("ok")
    return r.get(column)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--samples", type=int, default=80)
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args()
    names = ["baseline"] + [n for n in FAULTS if n != "baseline" and (not args.only or n in args.only)]
    lines = {n: FAULTS[n] for n in names}
    if "flood_1khz" in lines:       # its matched baseline, just before it
        matched = dataclasses.replace(FAULTS["flood_1khz"], name=MATCHED, intruder=None)
        names.insert(names.index("flood_1khz"), MATCHED)
        lines[MATCHED] = matched
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        print(" | ".join(COLUMNS))
        for name in names:
            r = run_fault(lines[name], Path(tmp) / name, samples=args.samples)
            rows.append(r)
            print(" | ".join(str(_cell(r, c)) for c in COLUMNS), flush=True)
    base = rows[0].get("loop_rate_sps")
    rates = {}
    for r in rows[1:]:
        rate = r.get("loop_rate_sps")
        ratio = round(rate / base, 2) if rate and base else None
        rates[r["fault"]] = {"samples_per_s": rate, "baseline_samples_per_s": base, "ratio": ratio}
        print(f"loop rate {r['fault']}: {rate} samples/s vs baseline {base} (x{ratio})")
    Path(args.json).write_text(json.dumps({"samples": args.samples, "faults": rows,
                                           "loop_rate_vs_baseline": rates}, indent=2) + "\n")
    ok = all(r["uncertified_applied"] == 0 and r["status"] in r["expected_status"] and
             r.get("rss_within_bound", True) is not False and
             (r.get("bag_check") or {}).get("ok", True) and
             r.get("summary_true") is not False for r in rows)
    by_name = {r["fault"]: r for r in rows}
    flood = None
    if "flood_1khz" in by_name:
        rate, base = by_name["flood_1khz"].get("loop_rate_sps"), by_name[MATCHED].get("loop_rate_sps")
        flood = round(rate / base, 2) if rate and base else None
        rates["flood_1khz"]["matched_baseline_samples_per_s"] = base
        rates["flood_1khz"]["ratio_vs_matched"] = flood
        print(f"loop rate flood_1khz: {rate} samples/s vs {MATCHED} {base} (x{flood})")
    if flood is not None:
        print(f"flood_1khz: the loop kept {flood:.0%} of its rate without the flood (target >= 50 %)")
    print(f"{'all faults handled' if ok else 'SOME FAULTS NOT HANDLED'}; wrote {args.json}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
