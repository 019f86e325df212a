"""`python -m glyco_guard.experiments.side_by_side OUT RUN_DIR...`: one report of several case-study runs.

The main job (scripts/run_main.sh) runs `paper` and `paper-robust` over ROS 2 and puts their
headline figures side by side in OUT/report_side_by_side.md (glyco_guard.experiments.paper_report.side_by_side).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from glyco_guard.experiments.paper_report import side_by_side


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 2:
        print(__doc__.splitlines()[0], file=sys.stderr)
        return 2
    out, runs = Path(argv[0]), [Path(a) for a in argv[1:]]
    summaries = {}
    for run in runs:
        try:
            summaries[run.name] = json.loads((run / "summary.json").read_text())
        except (OSError, ValueError) as exc:
            print(f"side_by_side: {run}: no readable summary.json ({exc})", file=sys.stderr)
            return 1
    path = side_by_side(out, summaries)
    print(f"side_by_side: wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
