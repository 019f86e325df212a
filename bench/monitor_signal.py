"""What a monitor could watch on this plant: the window-mean violation cost vs the window mean of the
filter's one-step mismatch estimate |m̂ − 1|, before and after the 30 % disturbance cut.

    PYTHONPATH=. .venv/bin/python bench/monitor_signal.py [--seeds 1-10] [--json FILE]

Per seed: `paper-robust`'s filter at a fixed θ (no adaptor, deadline lifted) for `--before` windows
of 48 samples, then disturbance_scale 0.7 for `--after` windows. For the log of each signal's window
means (the first window dropped: start-up): the sd over the stationary windows, their lag-1
correlation, and the cut's shift in units of that sd. The cost monitor's detection delay and ARL0
(docs/case_study_calibration.md §6.3) follow from the cost row: a shift of about one window sd on a
signal whose slow modes outlast a 4-window baseline. This bench measures whether the disturbance
estimate is a steadier signal; it does not change the monitor.
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from glyco_guard.experiments.campaign import parse_seeds
from glyco_guard.params.config import load_config, scenario_file
from glyco_guard.experiments.scenario_loop import build_loop
from safety_filter_node.filter_kernels import c_stdout_silenced

WINDOW = 48


def signals(seed: int, theta: float, before: int, after: int) -> dict[str, np.ndarray]:
    cfg = load_config(scenario_file("paper-robust"))
    cfg["safety_filter"]["deadline_ms"] = 60000.0
    loop = build_loop(cfg, seed, use_adaptor=False, theta=theta)
    deviation = []
    answer = loop.filter.filter

    def recorded(*args, **kwargs):
        r = answer(*args, **kwargs)
        deviation.append(float(np.mean(np.abs(np.asarray(r.mismatch) - 1.0))))
        return r

    loop.filter.filter = recorded
    loop.run(before * WINDOW)
    loop.plant.set_disturbance_scale(0.7)
    loop.run(after * WINDOW)
    return {"cost": np.asarray(loop.trajectory.cost), "mismatch": np.asarray(deviation)}


def shift_stats(per_sample: np.ndarray, before: int) -> dict:
    w = np.log(per_sample.reshape(-1, WINDOW).mean(axis=1))[1:]
    n = before - 1
    sd = float(np.std(w[:n], ddof=1))
    shift = float(np.mean(w[n:]) - np.mean(w[:n]))
    return {"window_sd_log": sd, "lag1_r": float(np.corrcoef(w[:n - 1], w[1:n])[0, 1]),
            "cut_shift_log": shift, "cut_shift_sd": shift / sd}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--theta", type=float, default=0.015, help="the campaigns' median θ*")
    ap.add_argument("--before", type=int, default=40, help="stationary windows")
    ap.add_argument("--after", type=int, default=20, help="windows after the cut")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    rows = []
    print(f"{'seed':>4s} {'signal':9s} {'window sd (log)':>15s} {'lag-1 r':>8s} {'cut shift':>10s} {'in sd':>6s}")
    for seed in parse_seeds(a.seeds):
        with c_stdout_silenced():
            sig = signals(seed, a.theta, a.before, a.after)
        for name, values in sig.items():
            r = {"seed": seed, "signal": name, **shift_stats(values, a.before)}
            rows.append(r)
            print(f"{seed:4d} {name:9s} {r['window_sd_log']:15.3f} {r['lag1_r']:+8.2f} "
                  f"{r['cut_shift_log']:+10.3f} {r['cut_shift_sd']:+6.1f}", flush=True)
    summary = {name: {"median_cut_shift_sd": float(np.median([r["cut_shift_sd"] for r in rows
                                                              if r["signal"] == name])),
                      "median_window_sd_log": float(np.median([r["window_sd_log"] for r in rows
                                                               if r["signal"] == name]))}
               for name in ("cost", "mismatch")}
    for name, s in summary.items():
        print(f"median over seeds, {name}: cut shift {s['median_cut_shift_sd']:+.1f} sd "
              f"(window sd {s['median_window_sd_log']:.3f} in log units)")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"theta": a.theta, "before": a.before, "after": a.after, "rows": rows,
                       "summary": summary}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
