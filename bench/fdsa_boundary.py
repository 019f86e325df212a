"""FDSA at the boundary θ_min = θ0 = 0: the paper's projection against the options, on a synthetic cost
matched to the `paper` plant (issue #14).

    .venv/bin/python bench/fdsa_boundary.py [--trials 400] [--seed 0] [--json FILE]

The cost: J0 = 1.086 at θ = 0.020, J(0) = 1.127, J(0.1) = 1.447 (the `paper` θ-sweep, seed 1) and a
48-sample window-mean sd of 0.30 (the plant's, docs/case_study_calibration.md §3.2); iid gamma samples,
so only the window-mean noise is matched, not the autocorrelation inside a window. Per option: the
fraction of episodes that end with θ* > 0, with θ* in the sweep's basin (0, 0.08], that ended by the
iteration cap, the mean iterations and the mean excess cost J(θ*) − J0 (95 % CI by the normal
approximation over trials).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np


from margin_adaptor_node.fdsa import FdsaConfig, FdsaLearner
from margin_adaptor_node.synthetic import SyntheticCost

PLANT_LIKE = SyntheticCost(J0=1.086, theta_opt=0.020, kappa_below=(1.127 - 1.086) / 0.020 ** 2,
                           kappa_above=(1.447 - 1.086) / 0.080 ** 2, window_sd=0.30)
BASIN = (0.0, 0.08)
OPTIONS = {
    "paper (project, 1)": {},
    "project, consecutive 3": {"consecutive": 3},
    "cut_not_small, 1": {"boundary": "cut_not_small"},
    "cut_not_small, 3": {"boundary": "cut_not_small", "consecutive": 3},
    "reflect, 1": {"boundary": "reflect"},
    "reflect, 3": {"boundary": "reflect", "consecutive": 3},
    "reflect, 2": {"boundary": "reflect", "consecutive": 2},
    "interior_start + project, 1": {"interior_start": True},
    "interior_start + reflect, 1": {"interior_start": True, "boundary": "reflect"},
    "interior_start + reflect, 2": {"interior_start": True, "boundary": "reflect", "consecutive": 2},
    "interior_start + cut_not_small, 3": {"interior_start": True, "boundary": "cut_not_small", "consecutive": 3},
    "interior_start + reflect, 3": {"interior_start": True, "boundary": "reflect", "consecutive": 3},
}


def episode(cfg: FdsaConfig, cost: SyntheticCost, rng) -> tuple[float, int, bool]:
    learner = FdsaLearner(cfg, cfg.theta0)
    iterations = 0
    while not learner.done:
        rec = learner.tell_mean(float(np.mean(cost.sample(learner.current_point, rng, cfg.n_eval))))
        iterations += rec is not None
    return float(learner.theta[0]), iterations, learner.exhausted


def measure(overrides: dict, trials: int, seed: int, cost: SyntheticCost = PLANT_LIKE) -> dict:
    cfg = dataclasses.replace(FdsaConfig(), **overrides)
    rng = np.random.default_rng(seed)
    res = [episode(cfg, cost, rng) for _ in range(trials)]
    th = np.array([r[0] for r in res])
    it = np.array([r[1] for r in res])
    ex = np.array([r[2] for r in res])
    excess = np.array([cost.mean(t) - cost.J0 for t in th])
    inb = (th > BASIN[0]) & (th <= BASIN[1])
    ci = lambda a: 1.96 * float(np.std(a, ddof=1)) / np.sqrt(len(a))  # noqa: E731
    return {"overrides": overrides, "trials": trials, "theta_gt_0": float(np.mean(th > 0)),
            "in_basin_gt_0": float(np.mean(inb)), "exhausted": float(np.mean(ex)),
            "iterations_mean": float(np.mean(it)), "theta_median": float(np.median(th)),
            "excess_cost_mean": float(np.mean(excess)), "excess_cost_ci95": ci(excess),
            "samples_mean": float(np.mean(it)) * 2 * cfg.n_eval}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    rows = {}
    print(f"{'option':36} {'θ*>0':>6} {'basin':>6} {'capped':>6} {'it':>5} {'samples':>7} {'θ* med':>7} "
          f"{'J(θ*)-J0 ± CI':>16}")
    for name, ov in OPTIONS.items():
        r = rows[name] = measure(ov, a.trials, a.seed)
        print(f"{name:36} {r['theta_gt_0']:6.2f} {r['in_basin_gt_0']:6.2f} {r['exhausted']:6.2f} "
              f"{r['iterations_mean']:5.1f} {r['samples_mean']:7.0f} {r['theta_median']:7.4f} "
              f"{r['excess_cost_mean']:8.4f} ± {r['excess_cost_ci95']:.4f}", flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
