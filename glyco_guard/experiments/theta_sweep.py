"""Paper Fig. 5: average violation cost against a fixed θ (no adaptor), the low-cost basin and argmin.

Per θ: `seeds` runs from the u0 steady state, each `warmup` samples discarded and then `windows`
windows of 48 samples; the θ's cost is the mean over all windows of all seeds (sem over windows).
Runs are spread over the cores with a ProcessPoolExecutor. The uncertainty is that of
`--scenario` (paper by default); config/theta_sweep.yaml sets the grid and the lengths.
"""
from __future__ import annotations


import numpy as np

from glyco_guard.params.config import load_config, scenario_file
from glyco_guard.experiments.case_study import calibration_of, run_fixed
from glyco_guard.experiments.common import (add_common_arguments, map_jobs, plt, prepare_out, save_figure,
                                            write_report, write_summary)


def add_arguments(parser) -> None:
    add_common_arguments(parser, default_seed=1)
    parser.add_argument("--scenario", default="paper", help="uncertainty of this scenario file")
    parser.add_argument("--quick", action="store_true", help="5 θ, 2 seeds, 2 windows (tests)")
    parser.add_argument("--jobs", type=int, default=2)


def sweep_config(scenario: str, extra=()) -> dict:
    return load_config(scenario_file(scenario), scenario_file("theta_sweep"), *extra)


def _one(job):
    cfg, seed, theta, warmup, windows, n_win = job
    tr = run_fixed(cfg, seed, warmup + windows * n_win, use_filter=True, theta=theta)
    c = np.asarray(tr["cost"], float)[warmup:]
    return c.reshape(windows, n_win).mean(axis=1)


def sweep(cfg: dict, thetas, seeds, warmup: int, windows: int, n_win: int = 48, jobs: int = 2) -> dict:
    work = [(cfg, s, float(th), warmup, windows, n_win) for th in thetas for s in seeds]
    res = map_jobs(_one, work, jobs)
    per = np.array(res).reshape(len(thetas), len(seeds) * windows)
    mean = per.mean(axis=1)
    sem = (per.std(axis=1, ddof=1) / np.sqrt(per.shape[1]) if per.shape[1] > 1
           else np.zeros(len(thetas)))
    i = int(np.argmin(mean))
    basin = [float(t) for t, m in zip(thetas, mean) if m <= mean[i] + 2 * sem[i]]
    return {"theta_grid": [float(t) for t in thetas], "cost_mean": mean.tolist(), "cost_sem": sem.tolist(),
            "theta_argmin": float(thetas[i]), "cost_min": float(mean[i]),
            "basin_theta_range": [min(basin), max(basin)], "windows_per_theta": int(per.shape[1])}


def run(args) -> int:
    import time
    out = prepare_out(args.out)
    cfg = sweep_config(args.scenario, args.config)
    sc = cfg["scenario"].get("sweep", {})
    if args.quick:
        thetas, nseeds, windows, warmup = np.linspace(0, 0.1, 5), 2, 2, 24
    else:
        thetas = np.linspace(0.0, float(sc.get("theta_max", 0.1)), int(sc.get("points", 16)))
        nseeds, windows, warmup = int(sc.get("seeds", 4)), int(sc.get("windows", 6)), int(sc.get("warmup", 96))
    seeds = [args.seed * 100 + j for j in range(nseeds)]
    t0 = time.perf_counter()
    r = sweep(cfg, thetas, seeds, warmup, windows, jobs=args.jobs)
    wall = time.perf_counter() - t0
    summary = {"scenario": args.scenario, "seed": args.seed, "seeds": seeds, "warmup_samples": warmup,
               "windows_per_seed": windows, **r, "wall_s": round(wall, 1),
               "calibration": calibration_of(args.scenario, cfg),
               "paper": {"theta_argmin": 0.026, "cost_min": 0.53}}
    write_summary(out, summary)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.errorbar(r["theta_grid"], r["cost_mean"], yerr=r["cost_sem"], marker="o", color="k")
    ax.axvspan(*r["basin_theta_range"], color="tab:green", alpha=0.15, label="within 2 sem of min")
    ax.axvline(0.026, color="tab:purple", ls="--", label="paper θ* = 0.026")
    ax.set_xlabel("θ")
    ax.set_ylabel("mean cost (48-sample windows)")
    ax.legend(fontsize=8)
    save_figure(fig, out, "fig5_theta_sweep")
    rows = "\n".join(f"| {t:.4f} | {m:.3f} | {s:.3f} |" for t, m, s in
                     zip(r["theta_grid"], r["cost_mean"], r["cost_sem"]))
    write_report(out, f"Cost against θ (Fig. 5), scenario {args.scenario}", [
        f"Command: `{summary['command']}`; seeds {seeds}; per seed {warmup} warm-up samples then "
        f"{windows} windows of 48; {r['windows_per_theta']} windows per θ; {wall:.0f} s.", "",
        f"argmin θ = {r['theta_argmin']:.4f} (paper 0.026), min cost {r['cost_min']:.3f} (paper 0.53); "
        f"low-cost basin (within 2 sem of the minimum) θ ∈ [{r['basin_theta_range'][0]:.4f}, "
        f"{r['basin_theta_range'][1]:.4f}].", "", "| θ | mean cost | sem |", "| --- | --- | --- |", rows,
        "", "Figure: fig5_theta_sweep.png."])
    print(f"[theta-sweep {args.scenario}] argmin {r['theta_argmin']:.4f}, min {r['cost_min']:.3f}, "
          f"basin {r['basin_theta_range']}; {wall:.0f} s; wrote {out}")
    return 0
