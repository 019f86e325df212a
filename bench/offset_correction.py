"""Measured method option: the filter with a bias-corrected prediction q̂ = q(x) + (q_meas − q(x_k)).

The paper's filter predicts the nominal q(x). When the measured uptake carries a slowly varying
plant-model mismatch, an output-disturbance estimate (offset-free MPC) held over the horizon is the
textbook fix; since g_e = q − q_ref is affine in the bias b, it equals the unchanged filter with the
margin θ + b. This script compares feedback only, the paper's filter and the corrected one at
θ = 0, 0.026, 0.1 on the same realisation (Fig. 1 length, 1152 samples).

    .venv/bin/python bench/offset_correction.py [--mismatch 0.12] [--hold-min 60] [--seed 1]
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


from glyco_guard.params.config import load_config, scenario_file
from glyco_guard.experiments.scenario_loop import build_loop
from margin_adaptor_node.violation_cost import violation_cost


def run(cfg, seed, theta, use_filter, corrected, samples):
    loop = build_loop(cfg, seed, use_filter=use_filter, use_adaptor=False, theta=0.0)
    model, costs = loop.plant.model, []
    for _ in range(samples):
        m = loop.measurement
        u = loop.controller.compute(m.p_g0)
        if use_filter:
            bias = m.q_glc - model.q_glc(m.x) if corrected else 0.0
            u = loop.filter.filter(m.x, u, theta + bias).u_applied
        loop.measurement = nxt = loop.plant.step(u)
        costs.append(violation_cost(nxt.q_glc, nxt.p_g0, loop.cost_config))
    return float(np.mean(costs))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mismatch", type=float, default=0.12)
    ap.add_argument("--hold-min", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--samples", type=int, default=1152)
    args = ap.parse_args()
    cfg = load_config(scenario_file("paper-literal"))
    cfg["perfusion_sim"]["uncertainty"].update(slow_noise=args.mismatch, slow_noise_hold_min=args.hold_min,
                                               measured_rate_includes_noise=True)
    cfg["safety_filter"].update(theta_min=-1.0, deadline_ms=1e4)   # room for θ + b; repeatable
    fb = run(cfg, args.seed, 0.0, False, False, args.samples)
    print(f"mismatch ±{args.mismatch} held {args.hold_min} min, seed {args.seed}: feedback only {fb:.3f}")
    print("theta   paper filter   bias-corrected")
    for theta in (0.0, 0.026, 0.1):
        print(f"{theta:<7} {run(cfg, args.seed, theta, True, False, args.samples):<14.3f} "
              f"{run(cfg, args.seed, theta, True, True, args.samples):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
