"""Any ROS controller, as it comes (issue #25): every case of glyco_guard/testkit/controller_interop.py.

    python bench/controller_interop.py --json OUT [--samples 80] [--only CASE ...] [--png PNG]

Runs each case (a full `glyco-guard run` over ROS 2 with a controller from examples/) in this
session and prints one line per case: case, mode (lockstep | realtime), completed, status,
uncertified_applied, fallbacks, stale_answers (the run's own count, summary.json `controller`),
followed (fraction of samples whose u_desired is the controller's own answer to that sample, from
its log), wall_s, then stale_seen (samples decided on an earlier sample's answer, counted here),
recovery_samples (crash cases) and the problems against the issue's acceptance ('-': none).
Writes OUT (JSON: one record per case) and a PNG (default OUT with .png): followed and stale
answers per case. Exit 1 if any case has a problem.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from glyco_guard.testkit.controller_interop import CASES, problems, run_case

COLUMNS = ("case", "mode", "completed", "status", "uncertified_applied", "fallbacks", "stale_answers",
           "followed", "wall_s", "stale_seen", "recovery_samples")


def plot(rows: list[dict], path: Path, samples: int) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = [r["case"] for r in rows]
    y = range(len(rows))
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 0.45 * len(rows) + 2.2), sharey=True)
    colors = ["tab:green" if not r["problems"] else "tab:red" for r in rows]
    a.barh(y, [r["followed"] or 0 for r in rows], color=colors)
    a.axvline(0.99, color="k", lw=0.8, ls="--")
    a.set_xlim(0, 1.02)
    a.set_xlabel("followed: u_desired = its own answer to that sample")
    a.set_yticks(list(y), names)
    a.invert_yaxis()
    for i, r in enumerate(rows):
        f = r["followed"] or 0
        said = "n/a (logs no answers)" if r["followed"] is None else r["followed"]
        a.text(0.01 if f > 0.3 else f + 0.01, i, f"{said}  {r['status']}", va="center",
               fontsize=8, color="white" if f > 0.3 else "black")
    b.barh([i - 0.2 for i in y], [r["stale_answers"] or 0 for r in rows], height=0.4,
           label="stale_answers: the run's count (summary.json controller block)",
           color="tab:orange")
    b.barh([i + 0.2 for i in y], [r["stale_seen"] for r in rows], height=0.4,
           label="stale seen: u_desired = the answer to an earlier sample (record vs log)",
           color="tab:gray")
    b.set_xlim(0, 1.15 * max([1] + [r["stale_answers"] or 0 for r in rows] +
                              [r["stale_seen"] for r in rows]))
    for i, r in enumerate(rows):
        b.text(0.05, i, f"{r['stale_answers']} / {r['stale_seen']}", va="center", fontsize=8)
    b.set_xlabel(f"samples (of {samples}) stale: the run's count / seen in the record")
    fig.legend(*b.get_legend_handles_labels(), loc="lower right", fontsize=8, ncol=2)
    fig.suptitle("A user's controller through glyco-guard run (red: a problem against issue #25)")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--samples", type=int, default=80)
    ap.add_argument("--only", nargs="*", default=None, choices=sorted(CASES))
    ap.add_argument("--png", default=None)
    args = ap.parse_args()
    names = [n for n in CASES if not args.only or n in args.only]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        print(" | ".join(COLUMNS) + " | problems", flush=True)
        for name in names:
            r = run_case(CASES[name], Path(tmp) / name, samples=args.samples)
            r["problems"] = problems(CASES[name], r)
            rows.append(r)
            print(" | ".join(str(r.get(c)) for c in COLUMNS) + " | " +
                  ("; ".join(r["problems"]) or "-"), flush=True)
    out = Path(args.json)
    # one line per case; the tree measured (these figures belong to that code)
    tree = subprocess.run(["git", "-C", str(Path(__file__).resolve().parents[1]), "describe", "--always",
                           "--dirty"], capture_output=True, text=True).stdout.strip()
    out.write_text(f'{{"samples": {args.samples}, "tree": {json.dumps(tree)}, "cases": [\n' +
                   ",\n".join(json.dumps(r) for r in rows) + "\n]}\n")
    png = Path(args.png) if args.png else out.with_suffix(".png")
    plot(rows, png, args.samples)
    bad = [r["case"] for r in rows if r["problems"]]
    print(f"{len(rows) - len(bad)} of {len(rows)} cases without a problem; wrote {out} and {png}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
