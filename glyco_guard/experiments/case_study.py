"""Shared pieces of the case-study experiments (intro, theta-sweep, paper, paper-literal).

Sample bookkeeping (the closed loop's documented order): trajectory index i holds the input u[i]
and the cost L of the measurement taken after it, cost[i]; the adaptor is told cost[i] at the
start of sample i + 1, so its sample counter n (= counts['samples']) corresponds to index n - 1.
A window closing at adaptor sample n therefore averages cost[n - n_win .. n - 1].
"""
from __future__ import annotations

import copy
import dataclasses
import time

import numpy as np

from glyco_guard.params.scenario_events import Event
from glyco_guard.params.config import load_config, scenario_file
from glyco_guard.experiments.common import map_jobs
from glyco_guard.experiments.scenario_loop import build_loop
from margin_adaptor_node.violation_cost import CostConfig, violation_cost

# Per scenario, the knobs that were fitted (dotted paths into the merged config) and to what.
CALIBRATION = {
    "paper": {
        "fitted": ["perfusion_sim.uncertainty.slow_noise", "perfusion_sim.uncertainty.slow_noise_hold_min"],
        "targets": {"cost_feedback_only_intro": 1.43, "cost_filter_theta0_intro": 1.06},
        "calibration_seed": 1,
    },
    "paper-literal": {"fitted": [], "targets": {}, "calibration_seed": None},
}
CALIBRATION["paper-robust"] = CALIBRATION["paper"]      # same plant and uncertainty, method options only
PAPER = {"intro_feedback": 1.43, "intro_theta0": 1.06, "intro_theta01": 1.28, "theta_star": 0.026,
         "cost_feedback_only": 1.34, "cost_theta_star": 0.53, "reduction_pct": 60.0,
         "theta_relearned": 0.021, "cost_relearned": 0.38}


def scenario_config(name: str, extra=()) -> dict:
    return load_config(scenario_file(name), *extra)


def get_path(cfg: dict, dotted: str):
    node = cfg
    for part in dotted.split("."):
        node = node[part]
    return node


def set_path(cfg: dict, dotted: str, value) -> dict:
    out = copy.deepcopy(cfg)
    node = out
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out


def calibration_of(scenario: str, cfg: dict) -> dict:
    cal = CALIBRATION.get(scenario, {"fitted": [], "targets": {}, "calibration_seed": None})
    return {"fitted": {k: get_path(cfg, k) for k in cal["fitted"]}, "targets": cal["targets"],
            "calibration_seed": cal["calibration_seed"]}


def cost_config(cfg: dict) -> CostConfig:
    c = dict(cfg["margin_adaptor"].get("cost", {}))
    return CostConfig(**c)


def run_fixed(cfg: dict, seed: int, samples: int, *, use_filter: bool, theta: float = 0.0,
              events: list | None = None, model=None, oracle: bool = False) -> dict:
    """Feedback only (use_filter False) or feedback + filter at a fixed θ, no adaptor
    (oracle: the filter predicts with the plant's true current mismatch)."""
    c = copy.deepcopy(cfg)
    c["scenario"]["events"] = []
    loop = build_loop(c, seed, use_filter=use_filter, use_adaptor=False, theta=theta, model=model,
                      oracle=oracle)
    # fresh copies: an Event remembers that it fired, and the same list serves several runs
    loop.events = [dataclasses.replace(e, fired_at=None) for e in (events or [])]
    return loop.run(samples).arrays()


def events_from_scale(scale, initial: float) -> list:
    """at_sample events that reproduce a recorded per-sample disturbance_scale sequence."""
    scale = np.asarray(scale, float)
    evs, prev = [], float(initial)
    for i, s in enumerate(scale):
        if s != prev:
            evs.append(Event(parameter="disturbance_scale", value=float(s), at_sample=i))
            prev = float(s)
    return evs


def run_until_windows(cfg: dict, seed: int, *, progress=None, model=None):
    """The scenario with filter and adaptor until the adaptor reports windows >= stop_after_windows
    (the ROS supervisor's rule) or the scenario's samples run out. Returns (loop, arrays, wall_s)."""
    sc = cfg["scenario"]
    cap = int(sc.get("samples", 300))
    stop = sc.get("stop_after_windows")
    loop = build_loop(cfg, seed, model=model)
    t0 = time.perf_counter()
    for i in range(cap):
        loop.step()
        if stop is not None and loop.adaptor is not None and \
                loop.adaptor.status()["counts"]["windows"] >= stop:
            break
        if progress is not None and (i + 1) % 500 == 0:
            progress(i + 1, cap, loop, time.perf_counter() - t0)
    return loop, loop.trajectory.arrays(), time.perf_counter() - t0


def mean_cost(cost, start: int = 0, stop: int | None = None) -> float:
    c = np.asarray(cost, float)[start:stop]
    return float(np.mean(c)) if c.size else float("nan")


def recompute_cost(trajectory: dict, cc: CostConfig) -> np.ndarray:
    return np.asarray(violation_cost(np.asarray(trajectory["q_glc"], float),
                                     np.asarray(trajectory["p_g0"], float), cc), float)


# ------------------------------------------------------------------------------------ calibration
def _intro_costs(job):
    cfg, seed, samples, knobs = job
    c = copy.deepcopy(cfg)
    for k, v in knobs.items():
        c = set_path(c, k, v)
    fb = run_fixed(c, seed, samples, use_filter=False)["cost"]
    f0 = run_fixed(c, seed, samples, use_filter=True, theta=0.0)["cost"]
    return float(np.mean(fb)), float(np.mean(f0))


def calibrate(base_cfg: dict, grid: dict, seed: int = 1, samples: int = 1152, jobs: int = 2,
              targets=(1.43, 1.06)) -> list[dict]:
    """Fig. 1's feedback-only and filter-at-θ=0 costs on one seed for every point of a knob grid
    (dotted path -> values); rows sorted by the relative fit residual sqrt(mean(((J - J_paper)/J_paper)^2))."""
    from itertools import product
    keys = list(grid)
    points = [dict(zip(keys, vals)) for vals in product(*(grid[k] for k in keys))]
    work = [(base_cfg, seed, samples, p) for p in points]
    res = map_jobs(_intro_costs, work, jobs)
    rows = []
    for p, (fb, f0) in zip(points, res):
        resid = float(np.sqrt(((fb - targets[0]) / targets[0]) ** 2 / 2 + ((f0 - targets[1]) / targets[1]) ** 2 / 2))
        rows.append({**p, "cost_feedback_only": fb, "cost_theta_0": f0, "residual_rel_rms": resid})
    return sorted(rows, key=lambda r: r["residual_rel_rms"])
