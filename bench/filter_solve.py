"""Closed-loop timing of the predictive filter against a naive Opti + IPOPT baseline.

Plant: PerfusionSimulator with the paper's uncertainties; controller: the P law with 5 %
explorative noise; filter at θ = 0.026. The baseline rebuilds a CasADi Opti problem every sample
(multiple shooting, same cost and constraints) and solves it with IPOPT from a cold start, on the
first `--baseline-samples` states/u_d of the same run (~5-8 s per sample, so 10 by default; IPOPT
is capped at BASELINE_WALL_S per sample, and a capped or failed sample counts with its time in
the baseline figures and in `baseline_failures`, not in the u difference). The
horizon scaling (N = 12, 48) runs the same closed loop for `--scaling-samples` samples each.
Defaults finish in ~3 minutes on the project's 2-core VM (plus ~15 s once if the filter's compiled
kernels are not cached yet). `*_ms` are wall times per filter call (`total_ms`), `cpu_*_ms` the
calling thread's CPU time around the same call: on a loaded machine compare the CPU figures. Usage:
    PYTHONPATH=. .venv/bin/python bench/filter_solve.py --json docs/results/filter_solve/n3.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import casadi as ca
import numpy as np

from controller_node.p_controller import PController, PControllerConfig
from perfusion_model.reactor import MINUTES_PER_DAY, N_STATES, ReactorModel
from perfusion_sim.simulator import PerfusionSimulator, UncertaintyConfig
from safety_filter_node.filter_config import FilterConfig
from safety_filter_node.predictive_filter import PredictiveFilter

THETA = 0.026
BASELINE_WALL_S = 30.0


def closed_loop(model, horizon, samples, seed=0, info=None):
    f = PredictiveFilter(model, FilterConfig(horizon=horizon, deadline_ms=1e4))
    if info is not None:
        info["kernels_compiled"] = all(f.kernels.compiled.values())
    sim = PerfusionSimulator(uncertainty=UncertaintyConfig(), seed=seed, u_initial=0.857, model=model)
    ctrl = PController(PControllerConfig(exploration=0.05), seed=seed)
    meas, recs, inputs = sim.measure(), [], []
    for _ in range(samples):
        u_d = ctrl.compute(meas.p_g0)
        inputs.append((meas.x.copy(), u_d))
        c = time.thread_time()
        r = f.filter(meas.x, u_d, THETA)
        r.cpu_ms = (time.thread_time() - c) * 1e3
        recs.append(r)
        meas = sim.step(r.u_applied)
    return recs, inputs


def baseline_solve(model, x, u_d, horizon, step):
    """Naive: build Opti every sample, IPOPT, cold start; returns (u_0, wall ms incl. build)."""
    t = time.perf_counter()
    opti = ca.Opti()
    U = opti.variable(horizon)
    X = opti.variable(N_STATES, horizon + 1)
    E = opti.variable(horizon)
    opti.minimize((u_d - U[0]) ** 2 + 1e8 * ca.sum1(E))
    opti.subject_to(X[:, 0] == x)
    for i in range(horizon):
        opti.subject_to(X[:, i + 1] == step(X[:, i], U[i], ca.DM.ones(N_STATES), 5 / MINUTES_PER_DAY))
        opti.subject_to(model.rates_fn(X[:, i + 1], ca.DM.ones(N_STATES))[0] - 1.67 + THETA <= E[i])
    opti.subject_to(opti.bounded(0, U, 1))
    opti.subject_to(E >= 0)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes",
                                                 "max_wall_time": BASELINE_WALL_S})
    try:
        u0 = float(opti.solve().value(U[0]))
    except RuntimeError:
        u0 = float("nan")
    return u0, (time.perf_counter() - t) * 1e3


def stats(recs):
    ms = np.array([r.total_ms for r in recs])
    cpu = np.array([r.cpu_ms for r in recs])
    return {"samples": len(recs), "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
            "cpu_median_ms": float(np.median(cpu)), "cpu_p99_ms": float(np.percentile(cpu, 99)),
            "cpu_max_ms": float(cpu.max()),
            "modified_fraction": float(np.mean([r.modified for r in recs])),
            "bound_violations": int(sum(not 0.0 <= r.u_applied <= 1.0 for r in recs)),
            "uncertified_passthroughs": int(sum((not r.certified) and r.u_applied == r.u_d for r in recs)),
            "fallbacks": int(sum(r.fallback != "none" for r in recs)),
            "solver_calls": int(sum(r.iterations > 0 for r in recs)),
            "max_slack": float(max(r.max_slack for r in recs if r.certified))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--baseline-samples", type=int, default=10)
    ap.add_argument("--scaling-samples", type=int, default=200)
    args = ap.parse_args()
    t_wall = time.perf_counter()
    model = ReactorModel()
    info = {}
    recs, inputs = closed_loop(model, 3, args.samples, info=info)
    out = {"command": " ".join(["bench/filter_solve.py"] + sys.argv[1:]), "N": 3, "theta": THETA}
    out.update(stats(recs))
    out.update(info)
    step = model.rk4_function(1)
    base = [baseline_solve(model, x, u_d, 3, step) for x, u_d in inputs[:args.baseline_samples]]
    base_ms = np.array([b[1] for b in base])
    diff = [abs(b[0] - r.u_applied) for b, r in zip(base, recs) if np.isfinite(b[0]) and r.certified]
    out.update({"baseline_samples": len(base), "baseline_wall_cap_s": BASELINE_WALL_S,
                "baseline_failures": int(sum(not np.isfinite(b[0]) for b in base)), "baseline_median_ms": float(np.median(base_ms)),
                "baseline_p99_ms": float(np.percentile(base_ms, 99)),
                "baseline_max_abs_u_difference": float(max(diff)) if diff else float("nan"),
                "speedup": float(np.median(base_ms) / out["median_ms"]), "scaling": []})
    for n in (12, 48):
        s = stats(closed_loop(model, n, args.scaling_samples)[0])
        out["scaling"].append({"N": n, "samples": s["samples"], "median_ms": s["median_ms"],
                               "p95_ms": s["p95_ms"], "p99_ms": s["p99_ms"], "max_ms": s["max_ms"],
                               "cpu_median_ms": s["cpu_median_ms"], "cpu_p99_ms": s["cpu_p99_ms"],
                               "cpu_max_ms": s["cpu_max_ms"],
                               "solver_calls": s["solver_calls"], "fallbacks": s["fallbacks"],
                               "bound_violations": s["bound_violations"],
                               "uncertified_passthroughs": s["uncertified_passthroughs"]})
    out["wall_s"] = time.perf_counter() - t_wall
    print(json.dumps(out, indent=2))
    with open(args.json, "w") as fh:
        json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
