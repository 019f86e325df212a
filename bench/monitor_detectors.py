"""Compare the cost-monitor detectors: false alarms per 100 stationary windows and delay after a mean drop.

    .venv/bin/python bench/monitor_detectors.py [--trials 1000] [--seed 0] [--json FILE]

Each trial: a fresh 48-sample baseline at θ_opt of the synthetic cost, 10 stationary windows, then windows
from the cost scaled by (1 − drop) until the first alarm.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from margin_adaptor_node.monitor import DETECTORS, MonitorConfig  # noqa: E402
from margin_adaptor_node.synthetic import SyntheticCost, detector_trials  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--window-sd", type=float, default=0.02)
    parser.add_argument("--drops", type=float, nargs="+", default=[0.3, 0.15, 0.1])
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    cost = SyntheticCost(window_sd=args.window_sd)
    rows = []
    print(f"{'detector':8} {'drop':>5} {'FA/100 win':>10} {'mean delay':>10} {'max':>4} {'<=2 win':>7} {'missed':>6}")
    for detector in DETECTORS:
        for drop in args.drops:
            r = detector_trials(cost, cost.theta_opt, MonitorConfig(detector=detector),
                                np.random.default_rng(args.seed), n_trials=args.trials, drop=drop)
            r["drop"] = drop
            rows.append(r)
            print(f"{detector:8} {drop:5.2f} {r['false_alarms_per_100_windows']:10.2f} "
                  f"{r['detection_delay_mean'] or float('nan'):10.2f} {r['detection_delay_max'] or 0:4d} "
                  f"{r['detected_within_2']:7.3f} {r['missed']:6d}", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"window_sd": args.window_sd, "results": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
