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
import time
from pathlib import Path

import numpy as np

from glyco_guard.experiments.case_study import (PAPER, calibration_of, cost_config, events_from_scale,
                                                recompute_cost, run_fixed, run_until_windows,
                                                scenario_config)
from glyco_guard.experiments.scenario_loop import adaptor_config
from glyco_guard.experiments.stats import paired_reduction
from glyco_guard.experiments.common import add_common_arguments, map_jobs, prepare_out, write_summary
from glyco_guard.experiments.paper_report import side_by_side, write_case_report  # noqa: F401  (side_by_side: CLI)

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


def _run_job(job):
    kind, cfg, seed, samples, arg = job
    if kind == "feedback":
        return run_fixed(cfg, seed, samples, use_filter=False, events=arg)
    if kind == "oracle":
        from glyco_guard.experiments.ceiling import _run
        return _run(arg)
    from glyco_guard.experiments.intro import _one
    return _one(arg)


def _comparison_runs(cfg, seed, n, events, thetas, n_intro, jobs):
    """(feedback only, the ceiling's oracle runs at `thetas`, Fig. 1's runs over `n_intro`
    samples): independent of each other given the seed and the event samples, so with `jobs` > 1
    they run side by side (the main job's analysis: ≈ 40 % of its wall time sequentially)."""
    from glyco_guard.experiments.intro import CASES
    work = [("feedback", cfg, seed, n, events)]
    work += [("oracle", cfg, seed, n, (cfg, seed, n, True, float(th), True, events)) for th in thetas]
    if n_intro:
        work += [("intro", cfg, seed, n_intro, (cfg, seed, n_intro, f, th)) for _, f, th in CASES]
    # the longest first (the oracle runs filter every sample), so no worker idles at the end
    order = sorted(range(len(work)), key=lambda i: (work[i][0] != "oracle", -work[i][3]))
    done = dict(zip(order, map_jobs(_run_job, [work[i] for i in order], jobs)))
    runs = [done[i] for i in range(len(work))]
    k = 1 + len(thetas)
    return runs[0], runs[1:k], runs[k:]


# ---------------------------------------------------------------------------------------- analysis
def _monitor_of(cfg: dict) -> dict:
    """What the run's monitor tested, for the reports."""
    m = adaptor_config(cfg).monitor
    return {"detector": m.detector, "signal": m.signal, "alpha": m.alpha,
            "baseline_windows": m.baseline_windows}


def analyse(out: Path, cfg: dict, seed: int, trajectory: dict, adaptor_history: dict, wall_s: float,
            source: str, scenario: str | None = None, sweep: dict | None = None,
            figures: bool = True, intro: bool = True, ceiling: bool | None = None,
            _keep: dict | None = None, jobs: int = 1) -> dict:
    """Summary, figures and report of a case-study run (see the module docstring). `jobs` > 1 runs
    the comparison runs (`_comparison_runs`) that many at a time (a campaign keeps 1: its
    workers already run tasks side by side)."""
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

    if ceiling is None:
        ceiling = bool(cfg["scenario"].get("ceiling", False))
    from glyco_guard.experiments.ceiling import ORACLE_THETAS
    thetas = tuple(cfg["scenario"].get("ceiling_thetas", ORACLE_THETAS)) if ceiling else ()
    n_intro = 0
    if intro:
        from glyco_guard.params.config import load_params_file, scenario_file
        n_intro = int(load_params_file(scenario_file("intro"))["scenario"].get("samples", 1152))
    # the feedback controller alone on the same realisation (same seed, same event samples)
    fb, oracle_runs, intro_runs = _comparison_runs(cfg, seed, n, events, thetas, n_intro, jobs)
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
        "monitor": _monitor_of(cfg),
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
        if "mismatch_deviation" in tr:     # the monitor's other signal, for bench/monitor_replay.py
            _keep["mismatch_deviation_filter"] = tr["mismatch_deviation"]
    window = _paired_or_none(cost[idx_star], cost_fb[idx_star]) if idx_star.size else None
    summary["whole_run"] = whole
    summary["paper_window"] = window
    summary["relearned_window"] = ci_re
    summary["reduction_whole_run_pct"] = whole["reduction_pct"]
    summary["reduction_whole_run_pct_ci95"] = whole["reduction_pct_ci95"]
    summary["cost_reduction_pct_ci95"] = window["reduction_pct_ci95"] if window else None
    # issue #14: this plant's ceiling on the same seed and samples (scenario.ceiling or ceiling=True)
    if ceiling:
        from glyco_guard.experiments.ceiling import ceiling_on
        ce = ceiling_on(cfg, cost_fb, fb, thetas, oracle_runs)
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
        from glyco_guard.experiments.intro import costs_of
        ic = costs_of(intro_runs)
        summary["intro"] = {"samples": n_intro, **ic,
                            "ranking_feedback_gt_theta01_gt_theta0":
                                ic["cost_feedback_only"] > ic["cost_theta_0p1"] > ic["cost_theta_0"]}
    if figures:
        from glyco_guard.experiments.paper_figures import figures as draw_figures
        draw_figures(out, tr, cost, fb, cost_fb, adaptor_history, seg, idx_star, change_idx, rho, cc, sweep)
    summary["analysis_s"] = round(time.perf_counter() - t0, 2)
    write_summary(out, summary)
    write_case_report(out, summary, cfg, scenario)
    return summary


# --------------------------------------------------------------------------------------- command line
def run_scenario(args, scenario: str) -> int:
    out = prepare_out(args.out)
    cfg = scenario_config(scenario, args.config)
    loop, tr, wall = run_until_windows(cfg, args.seed)
    sweep = None
    if getattr(args, "sweep", None):
        sweep = json.loads(Path(args.sweep).read_text())
    t0 = time.perf_counter()
    s = analyse(out, cfg, args.seed, tr, loop.adaptor.history, wall, "in-process", scenario=scenario,
                sweep=sweep, figures=not getattr(args, "no_figures", False), jobs=2)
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
