"""`glyco-guard experiment ceiling`: what a one-sided filter can reach on this plant, and what clipping can.

On one seed and one realisation (the same plant, exploration and P_G0-noise draws: they do not depend
on u), all paired sample by sample with the feedback controller alone:
- feedback only;
- the paper's filter (nominal model) at fixed θ on `--thetas`;
- the **oracle** filter: the same filter whose prediction uses the plant's true current multiplicative
  mismatch m (the held slow component of every state's reaction term, `current_mismatch`), at the
  same θ grid; the best θ of the grid on these very samples is the ceiling (in-sample, so optimistic:
  a ceiling);
- the after-the-fact clip: the feedback-only run with q_glc replaced by min(q_glc, q_glc_ref) and
  P_G0 moved by the map's change (its measurement noise kept), cost recomputed — no dynamics, no
  causality: what a perfect upper clipper of q_glc would give, not a reachable filter.
Every cost and reduction carries a 95 % CI (block bootstrap over whole-hour blocks of the paired
difference, glyco_guard.experiments.stats). `ceiling_on(...)` is shared with the case-study analysis
(`paper.analyse`), which runs it on the case study's own samples and disturbance change.
"""
from __future__ import annotations

import copy
import time

import numpy as np

from glyco_guard.experiments.case_study import calibration_of, cost_config, run_fixed, scenario_config
from glyco_guard.experiments.common import (add_common_arguments, map_jobs, plt, prepare_out, save_figure,
                                            write_report, write_summary)
from glyco_guard.experiments.stats import paired_reduction
from margin_adaptor_node.violation_cost import violation_cost
from perfusion_model.glycosylation import glycosylation_map

ORACLE_THETAS = (0.0, 0.01, 0.02)


def add_arguments(parser) -> None:
    add_common_arguments(parser, default_seed=1)
    parser.add_argument("--scenario", default="paper", help="uncertainty of this scenario file")
    parser.add_argument("--samples", type=int, default=1152, help="Fig. 1 length by default")
    parser.add_argument("--thetas", type=float, nargs="+", default=[0.0, 0.01, 0.02, 0.026])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--deadline-ms", type=float, default=60000.0,
                        help="filter deadline (lifted by default so load does not turn solves into fallbacks)")


def clipped_cost(fb: dict, cfg: dict) -> np.ndarray:
    """Cost of the feedback-only run with q_glc clipped at the bound after the fact."""
    cc = cost_config(cfg)
    g0 = glycosylation_map(cfg["perfusion_sim"].get("glycosylation"))
    q = np.asarray(fb["q_glc"], float)
    qc = np.minimum(q, cc.q_glc_ref)
    shift = np.array([float(g0(a)) - float(g0(b)) for a, b in zip(qc, q)])
    return np.asarray(violation_cost(qc, np.asarray(fb["p_g0"], float) + shift, cc), float)


def _run(job):
    cfg, seed, samples, use_filter, theta, oracle, events = job
    if oracle == "one_step":       # the filter's own per-state estimate (disturbance_estimate option)
        cfg = copy.deepcopy(cfg)
        cfg["safety_filter"]["disturbance_estimate"] = "one_step"
        oracle = False
    t0 = time.perf_counter()
    tr = run_fixed(cfg, seed, samples, use_filter=use_filter, theta=theta, events=events, oracle=oracle)
    out = {k: np.asarray(tr[k]) for k in ("q_glc", "p_g0", "cost", "solve_ms")}
    out["wall_s"] = time.perf_counter() - t0
    return out


def ceiling_on(cfg: dict, cost_fb, fb: dict, thetas, runs: list) -> dict:
    """Oracle filter at the best θ of `thetas` (`runs`: the oracle runs at them, made by the
    caller beside its other comparison runs), and the after-the-fact clip, paired with cost_fb."""
    costs = [np.asarray(r["cost"], float) for r in runs]
    means = [float(np.mean(c)) for c in costs]
    best = int(np.argmin(means))
    oracle = paired_reduction(costs[best], cost_fb)
    clip = paired_reduction(clipped_cost(fb, cfg), cost_fb)
    return {"oracle_thetas": [float(t) for t in thetas], "oracle_cost_per_theta": means,
            "oracle_theta_best": float(thetas[best]), "oracle": oracle, "clip": clip,
            "ceiling_reduction_pct": oracle["reduction_pct"],
            "ceiling_reduction_pct_ci95": oracle["reduction_pct_ci95"],
            "clip_reduction_pct": clip["reduction_pct"], "clip_reduction_pct_ci95": clip["reduction_pct_ci95"],
            "wall_s": round(sum(r["wall_s"] for r in runs), 1),   # the oracle runs' own time
            "_oracle_cost_best": costs[best]}


def _fmt_ci(r, key="reduction_pct"):
    lo, hi = r[f"{key}_ci95"]
    return f"{r[key]:.1f} % [{lo:.1f}, {hi:.1f}]"


def run(args) -> int:
    out = prepare_out(args.out)
    cfg = scenario_config(args.scenario, args.config)
    if args.deadline_ms:
        cfg["safety_filter"]["deadline_ms"] = float(args.deadline_ms)
    t0 = time.perf_counter()
    thetas = [float(t) for t in args.thetas]
    work = [(cfg, args.seed, args.samples, False, 0.0, False, None)]
    work += [(cfg, args.seed, args.samples, True, th, False, None) for th in thetas]
    work += [(cfg, args.seed, args.samples, True, th, True, None) for th in thetas]
    work += [(cfg, args.seed, args.samples, True, th, "one_step", None) for th in thetas]
    runs = map_jobs(_run, work, args.jobs)
    nt = len(thetas)
    fb, nominal, oracle, est = runs[0], runs[1:1 + nt], runs[1 + nt:1 + 2 * nt], runs[1 + 2 * nt:]
    cfb = np.asarray(fb["cost"], float)
    rows = {"feedback_only": {"cost": float(cfb.mean())}}
    nom = {f"{th:g}": paired_reduction(r["cost"], cfb) for th, r in zip(thetas, nominal)}
    orc = {f"{th:g}": paired_reduction(r["cost"], cfb) for th, r in zip(thetas, oracle)}
    one = {f"{th:g}": paired_reduction(r["cost"], cfb) for th, r in zip(thetas, est)}
    per_sample = {name: {"wall_ms_per_sample": 1e3 * float(np.mean([r["wall_s"] for r in rs])) / args.samples,
                         "solve_ms_median": float(np.median(np.concatenate([r["solve_ms"] for r in rs])))}
                  for name, rs in (("feedback_only", [fb]), ("filter", nominal), ("oracle", oracle),
                                   ("one_step", est))}
    clip = paired_reduction(clipped_cost(fb, cfg), cfb)
    best_nom = min(nom, key=lambda k: nom[k]["cost_filter"])
    best_orc = min(orc, key=lambda k: orc[k]["cost_filter"])
    best_one = min(one, key=lambda k: one[k]["cost_filter"])
    wall = time.perf_counter() - t0
    summary = {"scenario": args.scenario, "seed": args.seed, "samples": args.samples,
               "thetas": thetas, "cost_feedback_only": rows["feedback_only"]["cost"],
               "filter": nom, "oracle": orc, "one_step": one, "clip": clip, "cost_per_sample": per_sample,
               "filter_theta_best": float(best_nom), "oracle_theta_best": float(best_orc),
               "filter_reduction_pct": nom[best_nom]["reduction_pct"],
               "one_step_theta_best": float(best_one), "one_step_reduction_pct": one[best_one]["reduction_pct"],
               "ceiling_reduction_pct": orc[best_orc]["reduction_pct"],
               "ceiling_reduction_pct_ci95": orc[best_orc]["reduction_pct_ci95"],
               "clip_reduction_pct": clip["reduction_pct"], "calibration": calibration_of(args.scenario, cfg),
               "wall_s": round(wall, 1), "paper": {"reduction_pct": 60.0}}
    write_summary(out, summary)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, d, col in (("paper filter (nominal model)", nom, "tab:red"), ("oracle filter (true m)", orc, "tab:green"),
                         ("filter + one-step m estimate", one, "tab:orange")):
        y = [d[f"{t:g}"]["reduction_pct"] for t in thetas]
        e = np.array([[d[f"{t:g}"]["reduction_pct"] - d[f"{t:g}"]["reduction_pct_ci95"][0],
                       d[f"{t:g}"]["reduction_pct_ci95"][1] - d[f"{t:g}"]["reduction_pct"]] for t in thetas]).T
        ax.errorbar(thetas, y, yerr=e, marker="o", color=col, label=name, capsize=3)
    ax.axhline(clip["reduction_pct"], color="tab:blue", ls="--", label="after-the-fact clip of q_glc")
    ax.axhline(60, color="tab:purple", ls=":", label="paper > 60 %")
    ax.set_xlabel("θ")
    ax.set_ylabel("reduction vs feedback only (%), 95 % CI")
    ax.legend(fontsize=8)
    save_figure(fig, out, "fig_ceiling")
    lines = [f"Command: `{summary['command']}`; scenario `{args.scenario}`, seed {args.seed}, "
             f"{args.samples} samples from the u0 steady state, no disturbance change; {wall:.0f} s.", "",
             f"Feedback only: {cfb.mean():.3f}. Reductions paired with it (95 % CI, block bootstrap "
             "over whole-hour blocks):", "",
             "| θ | paper filter | filter + one-step m estimate | oracle filter (true current m) |",
             "| --- | --- | --- | --- |"]
    lines += [f"| {t:g} | {_fmt_ci(nom[f'{t:g}'])} | {_fmt_ci(one[f'{t:g}'])} | {_fmt_ci(orc[f'{t:g}'])} |"
              for t in thetas]
    lines += ["", "Cost per sample (wall ms of the whole closed-loop sample, mean over the θ runs; "
              "median solver ms): " + ", ".join(f"{k} {v['wall_ms_per_sample']:.2f} / {v['solve_ms_median']:.2f}"
                                                 for k, v in per_sample.items()) + "."]
    lines += ["", f"After-the-fact clip of q_glc at the bound on the feedback-only run: {_fmt_ci(clip)} "
              "(no dynamics and no causality: an upper bound for any clipper, not a filter).", "",
              f"Ceiling of a one-sided predictive filter on this plant: {_fmt_ci(orc[best_orc])} at "
              f"θ = {best_orc} (in-sample best of the grid). The paper's > 60 % is above it.", "",
              "Figure: fig_ceiling.png."]
    write_report(out, f"Ceiling on this plant ({args.scenario})", lines)
    cost_line = ", ".join(f"{k} {v['wall_ms_per_sample']:.2f}" for k, v in per_sample.items())
    print(f"[ceiling {args.scenario}] seed {args.seed}: feedback {cfb.mean():.3f}; filter best "
          f"{_fmt_ci(nom[best_nom])} at θ {best_nom}; oracle {_fmt_ci(orc[best_orc])} at θ {best_orc}; "
          f"one-step estimate {_fmt_ci(one[best_one])} at θ {best_one}; clip {_fmt_ci(clip)}; "
          f"ms/sample {cost_line}; "
          f"{wall:.0f} s; wrote {out}")
    return 0
