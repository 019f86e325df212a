"""The case study end to end (paper Figs. 3-4, 6): learn θ from θ0 = 0, baseline J*, 10 monitor windows,
all disturbances x 0.7, detection, re-learning, 10 more windows; plus the feedback controller alone on
the same uncertainty realisation for the cost comparison.

`analyse(...)` is shared with the ROS 2 run (`glyco-guard run --scenario paper`): given the filtered
run's per-sample arrays and the adaptor's history it runs the feedback-only comparison in process and
writes summary.json, the figures and report.md.

Which samples each cost averages (trajectory indices i: input u[i], cost of the measurement after it):
- cost_filter_theta_star: the J* baseline window plus the monitor windows that closed before the
  disturbance change (11 x 48 samples with the default scenario), all at θ* of the first episode;
- cost_feedback_only: the feedback-only run over exactly the same indices;
- cost_relearned: the baseline plus monitor windows of the episode that re-learned after the change;
  cost_feedback_only_relearned: feedback only over those indices.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from glyco_guard.experiments.case_study import (PAPER, calibration_of, cost_config, events_from_scale,
                                                recompute_cost, run_fixed, run_until_windows,
                                                scenario_config)
from glyco_guard.experiments.stats import paired_reduction
from glyco_guard.experiments.common import (SAMPLE_MIN, add_common_arguments, plt, prepare_out,
                                            save_figure, write_report, write_summary)

SCENARIO = "paper"
SUMMARY_KEYS = ("seed", "theta_star", "iterations_to_converge", "cost_feedback_only",
                "cost_filter_theta_star", "cost_reduction_pct", "monitor_alarms_before_change",
                "detection_windows_after_change", "theta_star_relearned", "cost_relearned", "samples",
                "wall_s", "calibration", "converged", "intro")


def add_arguments(parser) -> None:
    add_common_arguments(parser, default_seed=1)
    parser.add_argument("--sweep", default=None,
                        help="summary.json of a theta-sweep run to overlay on the cost-vs-theta figure")
    parser.add_argument("--no-figures", action="store_true", help="summary and report only")


# ------------------------------------------------------------------------------------ bookkeeping
def _window_indices(close_sample: int, n: int) -> np.ndarray:
    return np.arange(close_sample - n, close_sample)


def _segments(history: dict, n_eval: int, n_mon: int, change_idx: int | None, n_base: int | None = None) -> dict:
    """Index sets and per-episode results from the adaptor's history."""
    iters = history.get("iterations", [])
    wins = history.get("windows", [])
    episodes = sorted({int(r["episode"]) for r in iters} | {int(w["episode"]) for w in wins})
    out = {"episodes": {}}
    for e in episodes:
        it = [r for r in iters if int(r["episode"]) == e]
        ws = [w for w in wins if int(w["episode"]) == e]
        ep = {"iterations": len(it),
              "converged": bool(it and it[-1].get("converged")),
              "theta_start": float(np.ravel(it[0]["theta"])[0]) if it else None,
              "theta_star": float(np.ravel(it[-1]["theta_next"])[0]) if it else None,
              "learn_end_sample": int(it[-1]["sample"]) if it else None,
              "windows": ws}
        if ws:
            first = int(ws[0]["sample"])
            ep["baseline_idx"] = _window_indices(first - n_mon, n_base or n_mon)
            ep["J_star"] = float(ws[0]["J_star"])
        out["episodes"][e] = ep
    out["change_idx"] = change_idx
    return out


def _idx_windows(ws, n_mon):
    return [_window_indices(int(w["sample"]), n_mon) for w in ws]


def _paired_or_none(f, b):
    try:
        return paired_reduction(f, b)
    except ValueError:
        return None


# ---------------------------------------------------------------------------------------- analysis
def analyse(out: Path, cfg: dict, seed: int, trajectory: dict, adaptor_history: dict, wall_s: float,
            source: str, scenario: str | None = None, sweep: dict | None = None,
            figures: bool = True, intro: bool = True, ceiling: bool | None = None,
            _keep: dict | None = None) -> dict:
    """Summary, figures and report of a case-study run (see the module docstring)."""
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scenario = scenario or SCENARIO
    tr = {k: np.asarray(v) for k, v in trajectory.items()}
    cc = cost_config(cfg)
    n = int(len(tr["q_glc"]))
    cost = tr["cost"].astype(float) if "cost" in tr and len(tr["cost"]) == n else recompute_cost(tr, cc)
    fd = cfg["margin_adaptor"]["fdsa"]
    n_eval = int(fd.get("n_eval", 48))
    n_mon = int(cfg["margin_adaptor"]["monitor"].get("n_monitor", 48))
    rho = float(cfg["margin_adaptor"]["monitor"].get("rho_monitor", 0.1))
    n_base = n_mon * int(cfg["margin_adaptor"]["monitor"].get("baseline_windows", 1))
    scale0 = float(cfg["perfusion_sim"].get("uncertainty", {}).get("disturbance_scale", 1.0))
    ds = tr.get("disturbance_scale")
    if ds is None or len(ds) != n:
        # no per-sample scale recorded: the scenario's after_windows event fired when that window closed
        ds = np.full(n, scale0)
        for ev in cfg["scenario"].get("events") or []:
            wins = adaptor_history.get("windows", [])
            k = ev.get("at_sample")
            if ev.get("after_windows") is not None and len(wins) >= ev["after_windows"]:
                k = int(wins[ev["after_windows"] - 1]["sample"])
            if k is not None and k < n:
                ds[k:] = float(ev["value"])
    ds = np.asarray(ds, float)
    events = events_from_scale(ds, scale0)
    change_idx = events[0].at_sample if events else None

    # the feedback controller alone on the same realisation (same seed, same event samples)
    fb = run_fixed(cfg, seed, n, use_filter=False, events=events)
    cost_fb = np.asarray(fb["cost"], float)

    seg = _segments(adaptor_history, n_eval, n_mon, change_idx, n_base)
    eps = seg["episodes"]
    ep0 = eps.get(0, {})
    before = [w for w in ep0.get("windows", []) if change_idx is None or int(w["sample"]) <= change_idx]
    wins_all = adaptor_history.get("windows", [])
    after = [w for w in wins_all if change_idx is not None and int(w["sample"]) > change_idx]
    alarms_before = sum(1 for w in wins_all if w["triggered"] and
                        (change_idx is None or int(w["sample"]) <= change_idx))
    det = next((i + 1 for i, w in enumerate(after) if w["triggered"]), None)
    # θ* segment: baseline + monitor windows of episode 0 before the change
    if "baseline_idx" in ep0:
        idx_star = np.concatenate([ep0["baseline_idx"]] + _idx_windows(before, n_mon))
        idx_star = idx_star[(idx_star >= 0) & (idx_star < n)]
    else:
        idx_star = np.array([], int)
    c_star = float(np.mean(cost[idx_star])) if idx_star.size else None
    c_fb = float(np.mean(cost_fb[idx_star])) if idx_star.size else None
    red = 100.0 * (1 - c_star / c_fb) if c_star is not None and c_fb else None
    # re-learning episode: the one started by the first alarm after the change
    re_ep = None
    if det is not None:
        re_ep = next((e for e in sorted(eps) if e > 0 and eps[e]["theta_start"] is not None and
                      eps[e].get("learn_end_sample", -1) > change_idx), None)
    th_re = c_re = c_fb_re = None
    ci_re = None
    re_iters = re_conv = None
    if re_ep is not None:
        e = eps[re_ep]
        th_re, re_iters, re_conv = e["theta_star"], e["iterations"], e["converged"]
        if "baseline_idx" in e:
            idx_re = np.concatenate([e["baseline_idx"]] + _idx_windows(e["windows"], n_mon))
            idx_re = idx_re[(idx_re >= 0) & (idx_re < n)]
            c_re = float(np.mean(cost[idx_re]))
            c_fb_re = float(np.mean(cost_fb[idx_re]))
            ci_re = _paired_or_none(cost[idx_re], cost_fb[idx_re])
    summary = {
        "scenario": scenario, "source": source, "seed": seed,
        "theta_star": ep0.get("theta_star"), "iterations_to_converge": ep0.get("iterations"),
        "converged": ep0.get("converged"),
        "J_star": ep0.get("J_star"),
        "cost_feedback_only": c_fb, "cost_filter_theta_star": c_star, "cost_reduction_pct": red,
        "cost_samples_theta_star": int(idx_star.size),
        "monitor_windows_before_change": len(before),
        "monitor_alarms_before_change": alarms_before,
        "detection_windows_after_change": det,
        "theta_star_relearned": th_re, "relearn_iterations": re_iters, "relearn_converged": re_conv,
        "cost_relearned": c_re, "cost_feedback_only_relearned": c_fb_re,
        "change_at_sample": change_idx, "samples": n,
        "wall_s": round(float(wall_s), 2), "analysis_s": None,
        "calibration": calibration_of(scenario, cfg),
        "adaptor_windows": len(wins_all), "episodes": len(eps),
        "modified_fraction": float(np.mean(tr["modified"])) if "modified" in tr and len(tr["modified"]) else None,
        "mean_cost_whole_run": {"filter": float(np.mean(cost)), "feedback_only": float(np.mean(cost_fb))},
        "paper": PAPER,
    }
    # issue #14: every cost and reduction with a 95 % CI (block bootstrap over whole-hour blocks of
    # the paired run, glyco_guard.experiments.stats); the paper's window beside the whole run
    whole = paired_reduction(cost, cost_fb)
    if _keep is not None:                  # the campaign pools the per-sample pairs over seeds
        _keep["cost_filter"], _keep["cost_feedback_only"] = cost, cost_fb
    window = _paired_or_none(cost[idx_star], cost_fb[idx_star]) if idx_star.size else None
    summary["whole_run"] = whole
    summary["paper_window"] = window
    summary["relearned_window"] = ci_re
    summary["reduction_whole_run_pct"] = whole["reduction_pct"]
    summary["reduction_whole_run_pct_ci95"] = whole["reduction_pct_ci95"]
    summary["cost_reduction_pct_ci95"] = window["reduction_pct_ci95"] if window else None
    # issue #14: this plant's ceiling on the same seed and samples (scenario.ceiling or ceiling=True)
    if ceiling is None:
        ceiling = bool(cfg["scenario"].get("ceiling", False))
    if ceiling:
        from glyco_guard.experiments.ceiling import ORACLE_THETAS, ceiling_on
        thetas = tuple(cfg["scenario"].get("ceiling_thetas", ORACLE_THETAS))
        ce = ceiling_on(cfg, seed, n, cost_fb, fb, events, thetas=thetas)
        oracle_cost = ce.pop("_oracle_cost_best")
        if _keep is not None:
            _keep["cost_oracle"] = oracle_cost
        summary["ceiling"] = ce
        summary["ceiling_reduction_pct"] = ce["ceiling_reduction_pct"]
        summary["ceiling_reduction_pct_ci95"] = ce["ceiling_reduction_pct_ci95"]
        summary["clip_reduction_pct"] = ce["clip_reduction_pct"]
    if sweep:
        summary["sweep_argmin"] = sweep.get("theta_argmin")
        summary["sweep_min_cost"] = sweep.get("cost_min")
        if sweep.get("theta_grid") and summary["theta_star"] is not None:
            grid, costs = np.asarray(sweep["theta_grid"]), np.asarray(sweep["cost_mean"])
            summary["sweep_cost_at_theta_star"] = float(np.interp(summary["theta_star"], grid, costs))
            summary["theta_star_within_10pct_of_sweep_min"] = bool(
                summary["sweep_cost_at_theta_star"] <= 1.1 * sweep["cost_min"])
    if intro:
        # Fig. 1 on the same seed and uncertainty (config/intro.yaml's length), for the report table
        from glyco_guard.config import load_params_file, scenario_file
        from glyco_guard.experiments.intro import costs_of, simulate
        n_intro = int(load_params_file(scenario_file("intro"))["scenario"].get("samples", 1152))
        ic = costs_of(simulate(cfg, seed, n_intro, jobs=2))
        summary["intro"] = {"samples": n_intro, **ic,
                            "ranking_feedback_gt_theta01_gt_theta0":
                                ic["cost_feedback_only"] > ic["cost_theta_0p1"] > ic["cost_theta_0"]}
    if figures:
        _figures(out, tr, cost, fb, cost_fb, adaptor_history, seg, idx_star, change_idx, rho, cc, sweep)
    summary["analysis_s"] = round(time.perf_counter() - t0, 2)
    write_summary(out, summary)
    _report(out, summary, cfg, scenario)
    return summary


# ----------------------------------------------------------------------------------------- figures
def _shade(ax, tr, n):
    phase = tr.get("phase")
    if phase is None or len(phase) != n or not any(str(p) for p in phase):
        return
    colors = {"learning": ("tab:blue", 0.12), "baseline": ("tab:green", 0.25),
              "monitoring": ("tab:green", 0.12)}
    t = np.arange(n) * SAMPLE_MIN / 60
    start = 0
    for i in range(1, n + 1):
        if i == n or phase[i] != phase[start]:
            c = colors.get(str(phase[start]))
            if c:
                ax.axvspan(t[start], t[min(i, n - 1)], color=c[0], alpha=c[1], lw=0)
            start = i


def _figures(out, tr, cost, fb, cost_fb, hist, seg, idx_star, change_idx, rho, cc, sweep):
    n = len(cost)
    t = np.arange(n) * SAMPLE_MIN / 60
    th = np.asarray(tr["theta"], float)
    # Fig 3: θ and window means
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    _shade(axes[0], tr, n)
    axes[0].step(t, th, where="post", color="k")
    axes[0].set_ylabel("θ in force")
    _shade(axes[1], tr, n)
    for r in hist.get("iterations", []):
        s = int(r["sample"])
        for m, (p, J) in enumerate(zip(r["points"], r["J"])):
            ts = (s - (len(r["J"]) - m - 1) * 48) * SAMPLE_MIN / 60
            axes[1].plot(ts, J, "o", color="tab:blue", ms=3)
    for w in hist.get("windows", []):
        axes[1].plot(int(w["sample"]) * SAMPLE_MIN / 60, w["J_monitor"], "s",
                     color="tab:red" if w["triggered"] else "tab:green", ms=4)
    if change_idx is not None:
        for ax in axes:
            ax.axvline(change_idx * SAMPLE_MIN / 60, color="tab:purple", ls="--", lw=1)
    axes[1].set_ylabel("48-sample mean cost")
    axes[1].set_xlabel("time (h)")
    axes[0].set_title("θ adaptation (blue: learning, green: baseline/monitoring; dashed: disturbances x 0.7)")
    save_figure(fig, out, "fig3_theta_adaptation")
    # Fig 4: monitor windows with ±ρ·J*
    wins = hist.get("windows", [])
    if wins:
        fig, ax = plt.subplots(figsize=(9, 3.5))
        x = np.arange(1, len(wins) + 1)
        jm = [w["J_monitor"] for w in wins]
        lo = [w["band"][0] for w in wins]
        hi = [w["band"][1] for w in wins]
        ax.fill_between(x, lo, hi, step="mid", color="tab:green", alpha=0.2, label="±ρ·J*")
        ax.step(x, [w["J_star"] for w in wins], where="mid", color="tab:green", label="J*")
        ax.plot(x, jm, "o-", color="k", label="J_monitor")
        for i, w in enumerate(wins):
            if w["triggered"]:
                ax.plot(i + 1, w["J_monitor"], "o", color="tab:red", ms=9, mfc="none")
        nb = sum(1 for w in wins if change_idx is None or int(w["sample"]) <= change_idx)
        ax.axvline(nb + 0.5, color="tab:purple", ls="--", label="disturbances x 0.7")
        ax.set_xlabel("monitoring count")
        ax.set_ylabel("cost")
        ax.legend(fontsize=8)
        save_figure(fig, out, "fig4_monitor")
    # Fig 5: cost against θ (adaptor evaluations, + sweep)
    fig, ax = plt.subplots(figsize=(6, 4))
    for r in hist.get("iterations", []):
        col = "tab:blue" if int(r["episode"]) == 0 else "tab:orange"
        for p, J in zip(r["points"], r["J"]):
            ax.plot(np.ravel(p)[0], J, "o", color=col, ms=4, alpha=0.7)
    if sweep and sweep.get("theta_grid"):
        g, c, sd = (np.asarray(sweep[k]) for k in ("theta_grid", "cost_mean", "cost_sem"))
        ax.errorbar(g, c, yerr=sd, color="k", label="sweep (mean ± sem)")
        ax.legend(fontsize=8)
    ax.set_xlabel("θ")
    ax.set_ylabel("48-sample mean cost")
    ax.set_title("cost vs θ (blue: first learning, orange: re-learning)")
    save_figure(fig, out, "fig5_cost_vs_theta")
    # Fig 6: feedback only vs feedback + filter at θ*
    if idx_star.size:
        sl = slice(int(idx_star[0]), int(idx_star[-1]) + 1)
        ts = t[sl]
        fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
        axes[0].plot(ts, fb["q_glc"][sl], color="tab:blue", lw=0.8, label="feedback only")
        axes[0].plot(ts, tr["q_glc"][sl], color="tab:red", lw=0.8, label="feedback + filter (θ*)")
        axes[0].axhline(cc.q_glc_ref, color="goldenrod", lw=2)
        axes[0].set_ylabel("q_glc")
        axes[0].legend(fontsize=8)
        axes[1].plot(ts, fb["p_g0"][sl], color="tab:blue", lw=0.8)
        axes[1].plot(ts, tr["p_g0"][sl], color="tab:red", lw=0.8)
        axes[1].axhline(cc.p_g0_opt, color="goldenrod", lw=2)
        axes[1].set_ylabel("P_G0 (%)")
        axes[2].plot(ts, cost_fb[sl], color="tab:blue", lw=0.6,
                     label=f"feedback only, mean {np.mean(cost_fb[idx_star]):.2f}")
        axes[2].plot(ts, cost[sl], color="tab:red", lw=0.6,
                     label=f"with filter, mean {np.mean(cost[idx_star]):.2f}")
        axes[2].set_ylabel("L_k")
        axes[2].set_xlabel("time (h)")
        axes[2].legend(fontsize=8)
        save_figure(fig, out, "fig6_feedback_vs_filter")
    # violation cost over the whole run (48-sample running means)
    fig, ax = plt.subplots(figsize=(10, 3.5))
    k = 48
    if n >= k:
        ker = np.ones(k) / k
        ax.plot(t[k - 1:], np.convolve(cost_fb, ker, "valid"), color="tab:blue", label="feedback only")
        ax.plot(t[k - 1:], np.convolve(cost, ker, "valid"), color="tab:red", label="feedback + filter")
    if change_idx is not None:
        ax.axvline(change_idx * SAMPLE_MIN / 60, color="tab:purple", ls="--")
    ax.set_xlabel("time (h)")
    ax.set_ylabel("48-sample running mean of L_k")
    ax.legend(fontsize=8)
    save_figure(fig, out, "fig_violation_cost_over_time")


# ------------------------------------------------------------------------------------------ report
def _f(v, fmt="{:.3f}"):
    return "–" if v is None else fmt.format(v)


def _ci(r: dict | None, key: str, fmt="{:.3f}") -> str:
    """'value [lo, hi]' of r[key] with r[key + '_ci95'], '–' if missing."""
    if not r or r.get(key) is None:
        return "–"
    lo, hi = r[f"{key}_ci95"]
    return f"{fmt.format(r[key])} [{fmt.format(lo)}, {fmt.format(hi)}]"


def report_rows(s: dict, intro: dict | None = None) -> list[str]:
    """The "paper | this run | ceiling on this plant" table rows (also used by the tests)."""
    intro = intro or {}
    ce = s.get("ceiling") or {}
    wr, pw = s.get("whole_run"), s.get("paper_window")
    pct = "{:.1f} %"
    rows = ["| quantity | paper | this run | ceiling on this plant | fitted / predicted |",
            "| --- | --- | --- | --- | --- |"]
    fitted = bool(s["calibration"]["fitted"])
    fp = "fitted" if fitted else "predicted (literal, nothing fitted)"
    rows += [
        f"| Fig. 1 feedback only | 1.43 | {_f(intro.get('cost_feedback_only'))} | – | {fp} |",
        f"| Fig. 1 filter θ = 0 | 1.06 | {_f(intro.get('cost_theta_0'))} | – | {fp} |",
        f"| Fig. 1 filter θ = 0.1 | 1.28 | {_f(intro.get('cost_theta_0p1'))} | – | predicted |",
        f"| θ* from θ0 = 0 | 0.026 | {_f(s['theta_star'], '{:.4f}')} | – | predicted |",
        f"| FDSA iterations to converge | a few | {s['iterations_to_converge']} "
        f"({'converged' if s['converged'] else 'NOT converged'}) | – | predicted |",
        f"| cost, feedback only (Fig. 6) | 1.34 | {_ci(pw, 'cost_feedback_only') if pw else _f(s['cost_feedback_only'])} | – | predicted |",
        f"| cost, filter at θ* (Fig. 6) | 0.53 | {_ci(pw, 'cost_filter') if pw else _f(s['cost_filter_theta_star'])} | – | predicted |",
        f"| reduction | > 60 % | {_ci(pw, 'reduction_pct', pct) if pw else _f(s['cost_reduction_pct'], '{:.1f} %')} | – | predicted |",
        f"| cost, feedback only, whole run (paired) | – | {_ci(wr, 'cost_feedback_only')} | same run | predicted |",
        f"| cost, filter, whole run (paired) | – | {_ci(wr, 'cost_filter')} | {_ci(ce.get('oracle'), 'cost_filter')} "
        f"(oracle, θ = {ce.get('oracle_theta_best', '–')}) | predicted |",
        f"| reduction, whole run (paired) | > 60 % | {_ci(wr, 'reduction_pct', pct)} | "
        f"{_ci(ce.get('oracle'), 'reduction_pct', pct)} (oracle filter); clip {_ci(ce.get('clip'), 'reduction_pct', pct)} | predicted |",
        f"| alarms in monitor counts 1–10 | 0 | {s['monitor_alarms_before_change']} | – | predicted |",
        f"| detection after disturbances x 0.7 | count 11 (1st window) | "
        f"{'never' if s['detection_windows_after_change'] is None else 'window ' + str(s['detection_windows_after_change'])} | – | predicted |",
        f"| re-learned θ | 0.021 | {_f(s['theta_star_relearned'], '{:.4f}')} | – | predicted |",
        f"| cost after re-learning | 0.38 | {_f(s['cost_relearned'])} | – | predicted |",
        "| feedback / open loop to ±0.5 pt of 35 % | 50 / > 500 min | 50 / 335 min "
        "(`glyco-guard experiment openloop-vs-feedback`) | – | predicted |",
    ]
    return rows


def _report(out: Path, s: dict, cfg: dict, scenario: str) -> None:
    intro = s.get("intro")
    cal = s["calibration"]
    lines = [
        f"Source: {s['source']}. Scenario `{scenario}`, seed {s['seed']}, {s['samples']} samples, "
        f"wall {s['wall_s']} s. Command: `{' '.join(['glyco-guard'] + sys.argv[1:])}`.", "",
        "Calibration: " + (", ".join(f"`{k}` = {v}" for k, v in cal["fitted"].items()) +
                           f" fitted to {cal['targets']} on seed {cal['calibration_seed']}"
                           if cal["fitted"] else "none (the uncertainty exactly as printed)") +
        ". Everything else below is a prediction. See docs/case_study_calibration.md.", "",
    ] + report_rows(s, intro) + [
        "",
        "Definitions: cost_filter_theta_star = mean L_k over the J* baseline window plus the "
        f"{s['monitor_windows_before_change']} monitor windows before the change "
        f"({s['cost_samples_theta_star']} samples, all at θ*); cost_feedback_only = the feedback "
        "controller alone (same seed, same plant and exploration draws, disturbance change at the same "
        "sample) over exactly those samples; cost_relearned = baseline + monitor windows of the "
        "re-learned episode. The Fig. 1 rows are three fixed-θ runs (feedback only, θ = 0, θ = 0.1) "
        "of config/intro.yaml's length on the same seed and uncertainty (= `glyco-guard experiment "
        "intro --scenario <this scenario> --seed <seed>`).", "",
        f"Re-learning: {s['relearn_iterations']} iterations, converged {s['relearn_converged']}; "
        f"feedback only over the re-learned samples: {_f(s['cost_feedback_only_relearned'])}.",
        f"Whole-run mean cost: filter {s['mean_cost_whole_run']['filter']:.3f}, feedback only "
        f"{s['mean_cost_whole_run']['feedback_only']:.3f}.", "",
        "Two window definitions side by side: the paper's (J* baseline + the monitor windows before the "
        "change, rows 'cost, ... (Fig. 6)' and 'reduction') and the whole run, paired sample by sample "
        "with the feedback-only run (rows '... whole run'). Every [lo, hi] is a 95 % CI by block "
        "bootstrap over whole-hour blocks (12 samples) of the paired run "
        "(glyco_guard/experiments/stats.py). The ceiling column (when computed): the same filter "
        "predicting with the plant's true current mismatch at the best θ of "
        f"{(s.get('ceiling') or {}).get('oracle_thetas', '–')} on these samples, and the after-the-fact "
        "clip of q_glc at the bound on the feedback-only run (`glyco-guard experiment ceiling`).", "",
        "Figures: fig3_theta_adaptation.png, fig4_monitor.png, fig5_cost_vs_theta.png, "
        "fig6_feedback_vs_filter.png, fig_violation_cost_over_time.png.", "",
        "Differences from the paper and what explains them:",
        "- plant, medium, q_glc units, glycosylation map: reconstructions (docs/paper_deviations.md, "
        "Plant); q_glc is glucose-supply limited and P_G0's slope is 13.6 %/(pmol/(cell day));",
        "- P_k symmetric |P_G0 - 35| (deviations: P_k reading) and gain 0.08/pt (Controller): set the "
        "cost scale and the loop gain (~4) that suppresses slow disturbances;",
        "- FDSA descent sign, projection, gain restart (deviations: Margin adaptor): as documented;",
        "- measured q_glc and the slow plant-model mismatch (this scenario's calibration; "
        "docs/case_study_calibration.md): the only fitted knobs;",
        "- J(θ) flat, monitor false alarms, FDSA stopping at θ0 = 0: measured consequences of an "
        "uncertainty slow enough to give Fig. 1's swings (48-sample window means too noisy for "
        "ρ = 0.1 and for DJ at c_1 = 0.016); docs/case_study_calibration.md §3-4.",
    ]
    write_report(out, f"Case study ({scenario}) — paper vs this run", lines)


def side_by_side(out, summaries: dict) -> Path:
    """report_side_by_side.md: the headline figures of several case-study summaries (e.g. `paper`
    and `paper-robust`, name -> summary dict) in one table, for the main job."""
    out = Path(out)
    names = list(summaries)
    pct = "{:.1f} %"
    rows_def = [
        ("θ*", lambda s: _f(s.get("theta_star"), "{:.4f}"), "0.026"),
        ("FDSA iterations (converged)", lambda s: f"{s.get('iterations_to_converge')} ({s.get('converged')})", "a few"),
        ("reduction, paper window", lambda s: _ci(s.get("paper_window"), "reduction_pct", pct), "> 60 %"),
        ("reduction, whole run (paired)", lambda s: _ci(s.get("whole_run"), "reduction_pct", pct), "> 60 %"),
        ("ceiling on this plant (oracle filter)", lambda s: _ci((s.get("ceiling") or {}).get("oracle"), "reduction_pct", pct), "–"),
        ("cost, filter, whole run", lambda s: _ci(s.get("whole_run"), "cost_filter"), "–"),
        ("cost, feedback only, whole run", lambda s: _ci(s.get("whole_run"), "cost_feedback_only"), "–"),
        ("alarms in monitor counts 1–10", lambda s: str(s.get("monitor_alarms_before_change")), "0"),
        ("detection after the 30 % cut (windows)", lambda s: str(s.get("detection_windows_after_change")), "1"),
        ("re-learned θ", lambda s: _f(s.get("theta_star_relearned"), "{:.4f}"), "0.021"),
        ("cost after re-learning", lambda s: _f(s.get("cost_relearned")), "0.38"),
        ("samples / wall s", lambda s: f"{s.get('samples')} / {s.get('wall_s')}", "–"),
    ]
    lines = ["| quantity | paper | " + " | ".join(f"`{n}`" for n in names) + " |",
             "|" + " --- |" * (2 + len(names))]
    for label, get, paper_value in rows_def:
        lines.append(f"| {label} | {paper_value} | " + " | ".join(get(summaries[n]) for n in names) + " |")
    seeds = {n: summaries[n].get("seed") for n in names}
    lines += ["", f"Seeds: {seeds}. [lo, hi]: 95 % CI, block bootstrap over whole-hour blocks of the paired run."]
    return write_report_named(out, "report_side_by_side.md", "Case study side by side", lines)


def write_report_named(out: Path, name: str, title: str, lines: list[str]) -> Path:
    path = Path(out) / name
    path.write_text(f"# {title}\n\n" + "\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------------------------- run
def run_scenario(args, scenario: str) -> int:
    out = prepare_out(args.out)
    cfg = scenario_config(scenario, args.config)
    loop, tr, wall = run_until_windows(cfg, args.seed)
    sweep = None
    if getattr(args, "sweep", None):
        sweep = json.loads(Path(args.sweep).read_text())
    t0 = time.perf_counter()
    s = analyse(out, cfg, args.seed, tr, loop.adaptor.history, wall, "in-process", scenario=scenario,
                sweep=sweep, figures=not getattr(args, "no_figures", False))
    total = wall + (time.perf_counter() - t0)
    s["wall_s"] = round(total, 2)
    write_summary(out, s)
    print(f"[{scenario}] seed {args.seed}: θ* {s['theta_star']} in {s['iterations_to_converge']} it, "
          f"cost fb {s['cost_feedback_only']:.3f} vs θ* {s['cost_filter_theta_star']:.3f} "
          f"({s['cost_reduction_pct']:.1f} %), alarms before {s['monitor_alarms_before_change']}, "
          f"detection {s['detection_windows_after_change']}, θ re {s['theta_star_relearned']}, "
          f"cost re {s['cost_relearned']}; {s['samples']} samples, {total:.1f} s; wrote {out}")
    return 0


def run(args) -> int:
    return run_scenario(args, SCENARIO)
