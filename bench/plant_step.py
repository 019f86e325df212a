"""Plant simulator cost per 5-min sample, against a scipy BDF integration of the same model.

Ours: fixed-step RK4 (0.5-min steps, CasADi-evaluated right-hand side) with the paper's
uncertainty (perturbations redrawn every 0.5 min, input delay splitting the sample). Baseline in the
same run: scipy's BDF (rtol 1e-8, analytic Jacobian) over the same samples, noise-free. Also prints
the relative q_glc error of ours (noise-free) against that baseline over one day.

    .venv/bin/python bench/plant_step.py [--samples 288] [--json FILE]
"""
from __future__ import annotations

import argparse
import sys
import time

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp


from perfusion_model.reactor import MINUTES_PER_DAY, N_STATES, ReactorModel
from perfusion_sim.simulator import PerfusionSimulator, UncertaintyConfig

from harness import write_json


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=288)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    model = ReactorModel()
    x0 = model.steady_state(1.0)
    timings = {}
    for name, unc in (("noise_free", UncertaintyConfig().noise_free()), ("paper_noise", UncertaintyConfig())):
        sim = PerfusionSimulator(uncertainty=unc, x_initial=x0, u_initial=1.0, model=model, seed=0)
        t, q = [], []
        for _ in range(args.samples):
            t0 = time.perf_counter()
            q.append(sim.step(0.857).q_glc)
            t.append((time.perf_counter() - t0) * 1e3)
        timings[name] = (np.array(t), np.array(q))
    ones = np.ones(N_STATES)
    xs = ca.SX.sym("x", N_STATES)
    jac = ca.Function("J", [xs], [ca.jacobian(model.rhs_fn(xs, 0.857, ones), xs)])
    x, q_ref, t_ref = x0.copy(), [], []
    for _ in range(args.samples):
        t0 = time.perf_counter()
        sol = solve_ivp(lambda t, y: np.array(model.rhs_fn(y, 0.857, ones)).ravel(), (0, 5 / MINUTES_PER_DAY),
                        x, method="BDF", rtol=1e-8, atol=1e-10, jac=lambda t, y: np.array(jac(y)))
        x = sol.y[:, -1]
        t_ref.append((time.perf_counter() - t0) * 1e3)
        q_ref.append(model.q_glc(x))
    rel = np.max(np.abs(timings["noise_free"][1] - np.array(q_ref)) / np.array(q_ref))
    result = {"samples": args.samples,
              "ours_noise_free_ms_median": round(float(np.median(timings["noise_free"][0])), 3),
              "ours_paper_noise_ms_median": round(float(np.median(timings["paper_noise"][0])), 3),
              "ours_paper_noise_ms_p95": round(float(np.percentile(timings["paper_noise"][0], 95)), 3),
              "baseline_bdf_ms_median": round(float(np.median(t_ref)), 3),
              "speedup_vs_bdf": round(float(np.median(t_ref) / np.median(timings["noise_free"][0])), 1),
              "max_rel_error_q_glc_vs_bdf": float(rel), "target_rel_error": 1e-4}
    for key, value in result.items():
        print(f"{key:30s} {value}")
    write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
