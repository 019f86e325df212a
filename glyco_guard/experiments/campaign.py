"""`glyco-guard campaign`: the case study over many seeds (and scenarios, and config variants) as Dask tasks.

    glyco-guard campaign --scenario paper-robust --seeds 1-10 --json OUT.json
        [--scenario paper ...] [--variants NAME=dotted.path=VALUE[,path=VALUE] ...]
        [--workers 2 | --scheduler tcp://HOST:8786] [--out DIR] [--sweep SWEEP/summary.json]

One task = one (scenario, variant, seed): the in-process case study (`run_until_windows` +
`paper.analyse` without figures or the Fig. 1 runs; the ceiling when the scenario asks for it). Tasks
run on a dask.distributed LocalCluster (`--workers` processes, one thread each) or on the scheduler
given by `--scheduler` (its workers need this package installed). Progress is printed per finished
task. Every task writes `<out>/runs/<scenario>/<variant>/seed<N>.json` (+ `.npz` with the paired
per-sample costs); a rerun skips runs whose result exists (resume) unless `--fresh`.

OUT (`--json`): per scenario/variant `seeds` (per seed: seed, theta_star, theta_star_in_basin,
reduction_whole_run_pct, ceiling_reduction_pct, monitor_alarms_before_change,
detection_windows_after_change, cost_filter_theta_star, cost_relearned, and more) and `pooled`
(reduction_whole_run_pct, ceiling_reduction_pct, ci95, ...: two-stage block bootstrap, seeds then
whole-hour blocks, glyco_guard.experiments.stats.pooled_ratio); for the first scenario/variant these
two keys are also at the top level. `<out>/report.md` has the table, `<out>/fig_campaign.png` the
figure.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

# the basin of the `paper` θ-sweep (seed 1, 16 θ x 24 windows, docs/case_study_calibration.md §2),
# used when no --sweep is given
DEFAULT_BASIN = (0.0, 0.08)
SEED_KEYS = ("seed", "theta_star", "theta_star_in_basin", "reduction_whole_run_pct", "ceiling_reduction_pct",
             "monitor_alarms_before_change", "detection_windows_after_change", "cost_filter_theta_star",
             "cost_relearned")


def parse_seeds(text: str) -> list[int]:
    """'1-20', '1,3,5', '1-3,7' -> sorted unique seeds."""
    out = set()
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            a, b = part.split("-", 1)
            lo, hi = int(a), int(b)
            if hi < lo:
                raise ValueError(f"--seeds: empty range {part!r}")
            out.update(range(lo, hi + 1))
        else:
            out.add(int(part))
    if not out:
        raise ValueError("--seeds: no seeds")
    return sorted(out)


def parse_variant(text: str) -> tuple[str, dict]:
    """'name=a.b.c=1,d.e=true' -> (name, {'a.b.c': 1, 'd.e': True}); 'base' -> ('base', {})."""
    import yaml
    name, _, rest = text.partition("=")
    if not name:
        raise ValueError(f"--variants: {text!r} has no name")
    overrides = {}
    for item in filter(None, rest.split(",")):
        path, eq, value = item.partition("=")
        if not eq or not path:
            raise ValueError(f"--variants {name}: {item!r} is not dotted.path=value")
        overrides[path] = yaml.safe_load(value)
    return name, overrides


def add_arguments(parser) -> None:
    parser.add_argument("--scenario", action="append", required=True, help="scenario (repeat for several)")
    parser.add_argument("--seeds", default="1-10", help="e.g. 1-20 or 1,2,5")
    parser.add_argument("--variants", nargs="*", default=[], help="NAME=dotted.path=VALUE[,path=VALUE]")
    parser.add_argument("--json", type=Path, required=True, help="campaign result JSON")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: next to --json)")
    parser.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes")
    parser.add_argument("--scheduler", default=None, help="tcp://HOST:8786: use that scheduler instead")
    parser.add_argument("--sweep", type=Path, default=None, help="theta-sweep summary.json for the basin")
    parser.add_argument("--fresh", action="store_true", help="rerun finished runs instead of skipping them")
    parser.add_argument("--config", action="append", default=[], help="extra parameter file(s)")
    parser.add_argument("--deadline-ms", type=float, default=60000.0,
                        help="filter wall-clock deadline (default lifted: on a loaded machine a 50 ms "
                             "deadline turns late solves into fallbacks and the results into a load test; "
                             "0 keeps the scenario's)")


# ----------------------------------------------------------------------------------------- task
def run_case(scenario: str, variant: str, overrides: dict, seed: int, out_dir: str, extra_config=(),
             basin=DEFAULT_BASIN) -> dict:
    """One case study; writes its JSON and NPZ into out_dir and returns the per-seed record."""
    from glyco_guard.experiments import paper
    from glyco_guard.experiments.case_study import run_until_windows, scenario_config, set_path
    t0, c0 = time.perf_counter(), time.process_time()
    cfg = scenario_config(scenario, extra_config)
    for path, value in overrides.items():
        cfg = set_path(cfg, path, value)
    loop, tr, wall = run_until_windows(cfg, seed)
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    keep = {}
    s = paper.analyse(d / f"seed{seed}_analysis", cfg, seed, tr, loop.adaptor.history, wall,
                      "campaign", scenario=scenario, figures=False, intro=False, _keep=keep)
    th = s.get("theta_star")
    rec = {k: s.get(k) for k in SEED_KEYS if k in s}
    rec.update({
        "seed": seed, "scenario": scenario, "variant": variant, "overrides": overrides,
        "theta_star_in_basin": bool(th is not None and th > 0 and basin[0] <= th <= basin[1]),
        "basin": list(basin),
        "reduction_whole_run_pct_ci95": s.get("reduction_whole_run_pct_ci95"),
        "ceiling_reduction_pct": s.get("ceiling_reduction_pct"),
        "ceiling_reduction_pct_ci95": s.get("ceiling_reduction_pct_ci95"),
        "clip_reduction_pct": s.get("clip_reduction_pct"),
        "cost_reduction_pct": s.get("cost_reduction_pct"), "J_star": s.get("J_star"),
        "cost_relearned_below_J_star": (s.get("cost_relearned") is not None and s.get("J_star") is not None
                                        and s["cost_relearned"] < s["J_star"]),
        "cost_relearned_below_cost_filter_theta_star": (
            s.get("cost_relearned") is not None and s.get("cost_filter_theta_star") is not None
            and s["cost_relearned"] < s["cost_filter_theta_star"]),
        "iterations_to_converge": s.get("iterations_to_converge"), "converged": s.get("converged"),
        "theta_star_relearned": s.get("theta_star_relearned"), "samples": s.get("samples"),
        "wall_s": round(time.perf_counter() - t0, 1), "worker_pid": os.getpid(),
        # CPU seconds of this process: on a machine shared with other jobs the honest cost of a run
        "cpu_s": round(time.process_time() - c0, 1),
    })
    np.savez(d / f"seed{seed}.npz", **{k: np.asarray(v, float) for k, v in keep.items()})
    tmp = d / f".seed{seed}.json.tmp"
    tmp.write_text(json.dumps(rec, indent=2, default=float))
    os.replace(tmp, d / f"seed{seed}.json")            # the .json marks the run finished (resume)
    return rec


# ---------------------------------------------------------------------------------------- pooled
def pooled(records: list[dict], run_dir: Path) -> dict:
    from glyco_guard.experiments.stats import pooled_ratio
    triples = []
    for r in records:
        z = np.load(run_dir / f"seed{r['seed']}.npz")
        if "cost_oracle" not in z:
            triples = None
            break
        triples.append((z["cost_filter"], z["cost_oracle"], z["cost_feedback_only"]))
    out = {"seeds": len(records)}
    if triples:
        pr = pooled_ratio(triples)
        out.update({"reduction_whole_run_pct": pr["reduction_pct"], "ci95": pr["reduction_pct_ci95"],
                    "ceiling_reduction_pct": pr["ceiling_reduction_pct"],
                    "ceiling_ci95": pr["ceiling_reduction_pct_ci95"],
                    "ratio_to_ceiling": pr["ratio_to_ceiling"], "ratio_to_ceiling_ci95": pr["ratio_to_ceiling_ci95"]})
    else:
        from glyco_guard.experiments.stats import pooled_reduction
        pairs = [(np.load(run_dir / f"seed{r['seed']}.npz")["cost_filter"],
                  np.load(run_dir / f"seed{r['seed']}.npz")["cost_feedback_only"]) for r in records]
        pr = pooled_reduction(pairs)
        out.update({"reduction_whole_run_pct": pr["reduction_pct"], "ci95": pr["reduction_pct_ci95"],
                    "ceiling_reduction_pct": None, "ceiling_ci95": None})
    n = len(records)
    alarms = [r["monitor_alarms_before_change"] for r in records]
    det = [r["detection_windows_after_change"] for r in records]
    out.update({
        "theta_star_in_basin_seeds": sum(bool(r["theta_star_in_basin"]) for r in records),
        "no_false_alarm_1_10_seeds": sum(a == 0 for a in alarms),
        # undetected seeds count as infinitely late; None when the median itself is undetected
        "detection_delay_median": _finite(float(np.median([d if d is not None else np.inf for d in det]))) if n else None,
        "detected_seeds": sum(d is not None for d in det),
        "relearned_below_J_star_seeds": sum(bool(r["cost_relearned_below_J_star"]) for r in records),
        "relearned_below_cost_filter_theta_star_seeds": sum(bool(r["cost_relearned_below_cost_filter_theta_star"])
                                                            for r in records),
        "wall_s_per_run_median": float(np.median([r["wall_s"] for r in records])) if n else None,
        "cpu_s_per_run_median": (float(np.median([r["cpu_s"] for r in records]))
                                 if n and all("cpu_s" in r for r in records) else None),
    })
    return out


def _finite(v):
    return v if v is not None and np.isfinite(v) else None


def _f(v, fmt="{:.3f}"):
    return "–" if v is None else fmt.format(v)


def table(name: str, records: list[dict], pool: dict) -> list[str]:
    lines = [f"### `{name}`", "",
             "| seed | θ* | in basin | it | red. whole run % [CI] | ceiling % | alarms 1–10 | detect | "
             "J θ* | J re | J* | wall s | CPU s |", "|" + " --- |" * 13]
    for r in sorted(records, key=lambda r: r["seed"]):
        ci = r.get("reduction_whole_run_pct_ci95") or [None, None]
        lines.append(f"| {r['seed']} | {_f(r['theta_star'], '{:.4f}')} | {'yes' if r['theta_star_in_basin'] else 'no'} | "
                     f"{r['iterations_to_converge']} | {_f(r['reduction_whole_run_pct'], '{:.1f}')} "
                     f"[{_f(ci[0], '{:.1f}')}, {_f(ci[1], '{:.1f}')}] | {_f(r['ceiling_reduction_pct'], '{:.1f}')} | "
                     f"{r['monitor_alarms_before_change']} | {r['detection_windows_after_change']} | "
                     f"{_f(r['cost_filter_theta_star'])} | {_f(r['cost_relearned'])} | {_f(r.get('J_star'))} | {r['wall_s']} | {r.get('cpu_s', '–')} |")
    ci = pool.get("ci95") or [None, None]
    cc = pool.get("ceiling_ci95") or [None, None]
    rc = pool.get("ratio_to_ceiling_ci95") or [None, None]
    lines += ["", f"Pooled over {pool['seeds']} seeds: whole-run reduction {_f(pool['reduction_whole_run_pct'], '{:.1f}')} % "
              f"[{_f(ci[0], '{:.1f}')}, {_f(ci[1], '{:.1f}')}]; ceiling (oracle filter) "
              f"{_f(pool.get('ceiling_reduction_pct'), '{:.1f}')} % [{_f(cc[0], '{:.1f}')}, {_f(cc[1], '{:.1f}')}]; "
              f"ratio {_f(pool.get('ratio_to_ceiling'), '{:.2f}')} [{_f(rc[0], '{:.2f}')}, {_f(rc[1], '{:.2f}')}]. "
              f"θ* > 0 in basin: {pool['theta_star_in_basin_seeds']}/{pool['seeds']}; no alarm in counts 1–10: "
              f"{pool['no_false_alarm_1_10_seeds']}/{pool['seeds']}; detection delay median "
              f"{pool['detection_delay_median']} windows ({pool['detected_seeds']} detected); cost after re-learning "
              f"< J*: {pool['relearned_below_J_star_seeds']}/{pool['seeds']} (< cost at θ*: "
              f"{pool['relearned_below_cost_filter_theta_star_seeds']}/{pool['seeds']}).", ""]
    return lines


def figure(out: Path, groups: dict) -> Path:
    from glyco_guard.experiments.common import plt, save_figure
    fig, ax = plt.subplots(figsize=(9, 4))
    width = 0.8 / max(1, len(groups))
    for g, (name, (records, pool)) in enumerate(groups.items()):
        rs = sorted(records, key=lambda r: r["seed"])
        x = np.arange(len(rs)) + g * width
        y = [r["reduction_whole_run_pct"] for r in rs]
        lo = [y[i] - (r.get("reduction_whole_run_pct_ci95") or [y[i], y[i]])[0] for i, r in enumerate(rs)]
        hi = [(r.get("reduction_whole_run_pct_ci95") or [y[i], y[i]])[1] - y[i] for i, r in enumerate(rs)]
        ax.bar(x, y, width, yerr=[lo, hi], capsize=2, label=f"{name} (pooled {pool['reduction_whole_run_pct']:.1f} %)")
        ce = [r.get("ceiling_reduction_pct") for r in rs]
        if any(c is not None for c in ce):
            ax.plot(x, [c if c is not None else np.nan for c in ce], "k_", ms=12, mew=2)
    ax.axhline(60, color="tab:purple", ls=":", label="paper > 60 %")
    ax.set_xticks(np.arange(len(rs)) + width * (len(groups) - 1) / 2)
    ax.set_xticklabels([str(r["seed"]) for r in rs])
    ax.set_xlabel("seed")
    ax.set_ylabel("whole-run reduction (%), 95 % CI; — = ceiling")
    ax.legend(fontsize=7)
    return save_figure(fig, out, "fig_campaign")


# ------------------------------------------------------------------------------------------ run
# A local cluster's housekeeping, off or slowed: its scheduler and nannies share the main process and
# the workers' two cores (measured, 2 workers x 8 s of task: 0.50 -> 0.13 s of main-process CPU,
# wall 8.5 -> 8.15 s). No dashboard, one thread per worker and queued tasks: nothing to profile,
# steal or chart; the event-loop watchdog only warns.
QUIET_CLUSTER = {"distributed.worker.profile.enabled": False, "distributed.admin.tick.interval": "1s",
                 "distributed.admin.system-monitor.interval": "5s",
                 "distributed.scheduler.work-stealing": False}


def run(args) -> int:
    import dask
    from dask.distributed import Client, LocalCluster, as_completed
    seeds = parse_seeds(args.seeds)
    variants = [parse_variant(v) for v in args.variants] or [("base", {})]
    if args.deadline_ms:
        variants = [(n, {"safety_filter.deadline_ms": args.deadline_ms, **ov}) for n, ov in variants]
    out = args.out or args.json.parent / (args.json.stem + "_runs")
    out.mkdir(parents=True, exist_ok=True)
    basin = DEFAULT_BASIN
    if args.sweep:
        basin = tuple(json.loads(args.sweep.read_text())["basin_theta_range"])
    jobs, done = [], {}
    for sc in args.scenario:
        for vname, ov in variants:
            d = out / "runs" / sc / vname
            for s in seeds:
                key = (sc, vname, s)
                f = d / f"seed{s}.json"
                if f.exists() and not args.fresh:
                    done[key] = json.loads(f.read_text())
                else:
                    jobs.append((key, sc, vname, ov, s, str(d)))
    print(f"[campaign] {len(jobs) + len(done)} runs ({len(done)} finished earlier, skipped); "
          f"scenarios {args.scenario}, variants {[v for v, _ in variants]}, seeds {seeds[0]}-{seeds[-1]}",
          flush=True)
    t0 = time.perf_counter()
    cluster = None
    if jobs:
        if args.scheduler:
            client = Client(args.scheduler)
        else:
            with dask.config.set(QUIET_CLUSTER):
                cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                                       dashboard_address=None)
            client = Client(cluster)
        try:
            futs = {client.submit(run_case, sc, vn, ov, s, d, tuple(args.config), basin, pure=False): key
                    for key, sc, vn, ov, s, d in jobs}
            for k, fut in enumerate(as_completed(futs), 1):
                key = futs[fut]
                rec = fut.result()
                done[key] = rec
                print(f"[campaign] {k}/{len(jobs)} {key[0]}/{key[1]} seed {key[2]}: θ* {_f(rec['theta_star'], '{:.4f}')}, "
                      f"whole-run {_f(rec['reduction_whole_run_pct'], '{:.1f}')} % (ceiling "
                      f"{_f(rec['ceiling_reduction_pct'], '{:.1f}')} %), alarms 1-10 {rec['monitor_alarms_before_change']}, "
                      f"detect {rec['detection_windows_after_change']}; {rec['wall_s']} s "
                      f"(elapsed {time.perf_counter() - t0:.0f} s)", flush=True)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    wall = time.perf_counter() - t0
    groups = {}
    for sc in args.scenario:
        for vname, _ in variants:
            recs = [done[(sc, vname, s)] for s in seeds]
            name = sc if len(variants) == 1 else f"{sc}/{vname}"
            groups[name] = (recs, pooled(recs, out / "runs" / sc / vname))
    first = next(iter(groups.values()))
    result = {"command": " ".join(["glyco-guard"] + sys.argv[1:]), "seeds": first[0], "pooled": first[1],
              "groups": {n: {"seeds": r, "pooled": p} for n, (r, p) in groups.items()},
              "basin": list(basin), "workers": None if args.scheduler else args.workers,
              "scheduler": args.scheduler, "wall_s": round(wall, 1), "runs_executed": len(jobs),
              "runs_skipped": len(done) - len(jobs)}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2, default=float))
    lines = [f"Command: `{result['command']}`; {len(jobs)} runs executed in {wall:.0f} s "
             f"({'scheduler ' + args.scheduler if args.scheduler else f'LocalCluster, {args.workers} workers'}), "
             f"{result['runs_skipped']} resumed. θ-sweep basin {list(basin)}. CIs: 95 %, two-stage block "
             "bootstrap (seeds, then whole-hour blocks of the paired runs).", ""]
    for name, (recs, pool) in groups.items():
        lines += table(name, recs, pool)
    figure(out, groups)
    lines += ["Figure: fig_campaign.png (bars: whole-run reduction per seed with 95 % CI; black ticks: the ceiling)."]
    from glyco_guard.experiments.common import write_report
    write_report(out, "Campaign", lines)
    print("\n".join(lines))
    print(f"[campaign] wrote {args.json} and {out}/report.md ({wall:.0f} s)")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="glyco-guard campaign", description=__doc__.splitlines()[0])
    add_arguments(ap)
    return run(ap.parse_args(argv))
