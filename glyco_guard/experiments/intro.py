"""Paper Fig. 1: feedback only, feedback + filter at θ = 0 and at θ = 0.1, same uncertainty realisation.

The uncertainty is that of a case-study scenario (`--scenario paper` by default, or `paper-literal`);
config/intro.yaml only sets the length of the run. The three runs share the seed, hence the same plant
and exploration draws (the plant's draws do not depend on u). Paper: 1.43 / 1.06 / 1.28.
"""
from __future__ import annotations


import numpy as np

from glyco_guard.params.config import load_config, scenario_file
from perfusion_model.operating_point import P_G0_OPT, Q_GLC_REF
from glyco_guard.experiments.case_study import PAPER, calibration_of, run_fixed
from glyco_guard.experiments.common import (SAMPLE_MIN, add_common_arguments, map_jobs, plt, prepare_out,
                                            save_figure, write_report, write_summary)

CASES = (("feedback only", False, 0.0), ("filter, θ = 0", True, 0.0), ("filter, θ = 0.1", True, 0.1))
KEYS = ("cost_feedback_only", "cost_theta_0", "cost_theta_0p1")


def add_arguments(parser) -> None:
    add_common_arguments(parser, default_seed=1)
    parser.add_argument("--scenario", default="paper", help="uncertainty of this scenario file")
    parser.add_argument("--samples", type=int, default=None, help="override config/intro.yaml")
    parser.add_argument("--jobs", type=int, default=2)


def intro_config(scenario: str, extra=()) -> dict:
    return load_config(scenario_file(scenario), scenario_file("intro"), *extra)


def _one(job):
    cfg, seed, samples, use_filter, theta = job
    tr = run_fixed(cfg, seed, samples, use_filter=use_filter, theta=theta)
    return {k: np.asarray(tr[k]) for k in ("q_glc", "p_g0", "cost", "u_applied", "modified")}


def simulate(cfg: dict, seed: int, samples: int, jobs: int = 2) -> list[dict]:
    return map_jobs(_one, [(cfg, seed, samples, f, th) for _, f, th in CASES], jobs)


def costs_of(runs) -> dict:
    return {k: float(np.mean(r["cost"])) for k, r in zip(KEYS, runs)}


def run(args) -> int:
    out = prepare_out(args.out)
    cfg = intro_config(args.scenario, args.config)
    samples = args.samples or int(cfg["scenario"].get("samples", 1152))
    runs = simulate(cfg, args.seed, samples, args.jobs)
    c = costs_of(runs)
    ranking_ok = c["cost_feedback_only"] > c["cost_theta_0p1"] > c["cost_theta_0"]
    summary = {"scenario": args.scenario, "seed": args.seed, "samples": samples, **c,
               "q_glc_sd": {k: float(np.std(r["q_glc"])) for k, r in zip(KEYS, runs)},
               "q_glc_mean": {k: float(np.mean(r["q_glc"])) for k, r in zip(KEYS, runs)},
               "violation_fraction": {k: float(np.mean(r["q_glc"] > Q_GLC_REF)) for k, r in zip(KEYS, runs)},
               "ranking_feedback_gt_theta01_gt_theta0": ranking_ok,
               "calibration": calibration_of(args.scenario, cfg),
               "paper": {"cost_feedback_only": PAPER["intro_feedback"], "cost_theta_0": PAPER["intro_theta0"],
                         "cost_theta_0p1": PAPER["intro_theta01"]}}
    write_summary(out, summary)
    t = np.arange(samples) * SAMPLE_MIN / 60
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for (label, _, _), r, col in zip(CASES, runs, ("tab:blue", "tab:red", "goldenrod")):
        axes[0].plot(t, r["q_glc"], color=col, lw=0.7, label=label)
        axes[1].plot(t, r["p_g0"], color=col, lw=0.7)
        axes[2].plot(t, r["cost"], color=col, lw=0.5, label=f"{label}: mean {np.mean(r['cost']):.2f}")
    axes[0].axhline(Q_GLC_REF, color="purple")
    axes[1].axhline(P_G0_OPT, color="purple")
    axes[0].set_ylabel("q_glc")
    axes[1].set_ylabel("P_G0 (%)")
    axes[2].set_ylabel("L_k")
    axes[2].set_xlabel("time (h)")
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=8)
    save_figure(fig, out, "fig1_intro")
    fit = "fitted" if summary["calibration"]["fitted"] else "predicted"
    write_report(out, f"Introductory example (Fig. 1), scenario {args.scenario}", [
        f"Command: `{summary['command']}`; seed {args.seed}, {samples} samples (5 min) from the u0 steady state.",
        "", "| case | paper | this run | q_glc sd | fitted / predicted |", "| --- | --- | --- | --- | --- |",
        f"| feedback only | 1.43 | {c['cost_feedback_only']:.3f} | {summary['q_glc_sd']['cost_feedback_only']:.4f} | {fit} |",
        f"| filter θ = 0 | 1.06 | {c['cost_theta_0']:.3f} | {summary['q_glc_sd']['cost_theta_0']:.4f} | {fit} |",
        f"| filter θ = 0.1 | 1.28 | {c['cost_theta_0p1']:.3f} | {summary['q_glc_sd']['cost_theta_0p1']:.4f} | predicted |",
        "", f"Ranking feedback only > θ = 0.1 > θ = 0: {'yes' if ranking_ok else 'NO'}.",
        "Figure: fig1_intro.png."])
    print(f"[intro {args.scenario}] seed {args.seed}: feedback {c['cost_feedback_only']:.3f}, "
          f"θ=0 {c['cost_theta_0']:.3f}, θ=0.1 {c['cost_theta_0p1']:.3f}; wrote {out}")
    return 0
