"""The filter's QP solver inside sqpmethod: qpOASES (hot-started by CasADi) vs qrqp, in closed loop.

    PYTHONPATH=. .venv/bin/python bench/filter_qp_solver.py [--samples 1200] [--seed 1] [--json FILE]
        [--horizons 3 12 48] [--solvers sqp_qpoases qpoases_fresh sqp_qrqp_cold sqp_qrqp]

For each scenario mode (`paper`: nominal prediction; `paper-robust`: one-step mismatch estimate;
`oracle`: the ceiling's filter, true held mismatch) and each solver, one in-process closed loop at a
fixed θ (no adaptor, deadline lifted so that only the solver decides), then: samples that needed
the NLP, solver failures (fallbacks), wall ms of the solve path (p50 / p95 / p99 / max), whole-loop
seconds and the mean violation cost. A third row per mode, `qpoases_fresh`, rebuilds the solver
after every failure and retries: it isolates the cause (CasADi's qpOASES interface hot-starts
every QP from the previous one's working set, and after a failed homotopy the following hot
starts keep failing; a fresh instance solves the same problems). `sqp_qrqp_cold` is qrqp started
from zero multipliers (the default before the witness's active-set guess). Times are wall and
thread CPU of the solve path: on a loaded machine the CPU column is the one to compare.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter

import numpy as np

from glyco_guard.params.config import load_config
from glyco_guard.experiments.scenario_loop import build_loop
from safety_filter_node.filter_kernels import c_stdout_silenced

MODES = {"paper": ("config/paper.yaml", False), "paper-robust": ("config/paper_robust.yaml", False),
         "oracle": ("config/paper_robust.yaml", True)}


SOLVERS = ("sqp_qpoases", "qpoases_fresh", "sqp_qrqp_cold", "sqp_qrqp")


def run(mode: str, solver: str, samples: int, seed: int, theta: float, horizon: int | None = None) -> dict:
    path, oracle = MODES[mode]
    cfg = load_config(path)
    cfg["safety_filter"].update(deadline_ms=60000.0, solver={"qpoases_fresh": "sqp_qpoases",
                                                             "sqp_qrqp_cold": "sqp_qrqp"}.get(solver, solver))
    if horizon is not None:
        cfg["safety_filter"]["horizon"] = horizon
    loop = build_loop(cfg, seed, use_adaptor=False, theta=theta, oracle=oracle)
    f = loop.filter
    if solver == "sqp_qrqp_cold":
        f._warm_lam = False
    certify = f._certify
    rows = []

    def timed(*args):
        t, c = time.perf_counter(), time.thread_time()
        r = certify(*args)
        if solver == "qpoases_fresh" and r[5].startswith("solver failed"):
            f._build_solver()
            r = certify(*args)
        rows.append((r[4], r[5], (time.perf_counter() - t) * 1e3, (time.thread_time() - c) * 1e3))
        return r

    f._certify = timed
    t0 = time.perf_counter()
    loop.run(samples)
    wall = time.perf_counter() - t0
    solved = np.array([ms for it, _, ms, _ in rows if it > 0])
    solved_cpu = np.array([cpu for it, _, _, cpu in rows if it > 0])
    fails = Counter(fail.split(":")[0] for _, fail, _, _ in rows if fail)
    cost = np.asarray(loop.trajectory.cost)
    return {"mode": mode, "solver": solver, "horizon": f.N, "samples": samples, "loop_s": round(wall, 2),
            "solved_samples": int(solved.size), "failures": int(sum(fails.values())),
            "failure_kinds": dict(fails),
            "fallbacks": int(sum(1 for fb in loop.trajectory.fallback if fb not in ("", "none"))),
            "solve_ms_p50_p95_p99_max": [round(float(v), 1) for v in
                                         (*np.percentile(solved, [50, 95, 99]), solved.max())],
            "solve_cpu_ms_p50_p95_p99_max": [round(float(v), 1) for v in
                                             (*np.percentile(solved_cpu, [50, 95, 99]), solved_cpu.max())],
            "mean_cost": round(float(cost.mean()), 5)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--theta", type=float, default=0.01)
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    ap.add_argument("--horizons", nargs="+", type=int, default=[None],
                    help="filter horizons (default: each config's own)")
    ap.add_argument("--solvers", nargs="+", default=list(SOLVERS), choices=list(SOLVERS))
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    out = []
    print(f"{'mode':13s} {'N':>3s} {'solver':14s} {'loop s':>7s} {'solved':>6s} {'fails':>5s} "
          f"{'solve ms p50/p95/p99/max':>26s} {'CPU ms p50/p95/p99/max':>26s} {'mean cost':>9s}")
    for mode in a.modes:
        for horizon in a.horizons:
            for solver in a.solvers:
                with c_stdout_silenced():       # qpOASES prints every failed homotopy from C
                    r = run(mode, solver, a.samples, a.seed, a.theta, horizon)
                out.append(r)
                print(f"{mode:13s} {r['horizon']:3d} {solver:14s} {r['loop_s']:7.2f} {r['solved_samples']:6d} "
                      f"{r['failures']:5d} {'/'.join(str(v) for v in r['solve_ms_p50_p95_p99_max']):>26s} "
                      f"{'/'.join(str(v) for v in r['solve_cpu_ms_p50_p95_p99_max']):>26s} "
                      f"{r['mean_cost']:9.5f}", flush=True)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"seed": a.seed, "theta": a.theta, "command": " ".join(["bench/filter_qp_solver.py"]
                                                                            + (argv or sys.argv[1:])),
                       "runs": out}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
