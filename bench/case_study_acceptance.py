"""Issue #7 acceptance table: the `paper` case study on the default seed and 5 more, plus the sweep.

    .venv/bin/python bench/case_study_acceptance.py [--scenario paper] [--seeds 1 2 3 4 5 6]
        [--sweep DIR/summary.json] [--out /tmp/case_study_acceptance]

With `--from-campaign OUT.json` the runs come from `glyco-guard campaign` (Dask) and the issue #14
lines are printed instead.

Lines checked per seed (docs/case_study_calibration.md): reduction >= 60 %; FDSA from θ0 = 0 converged
in <= 15 iterations with θ* > 0; J(θ*) (sweep curve at θ*) within 10 % of the sweep minimum; no alarm
in the 10 windows before the change; detection within 2 windows after it; re-learned θ < θ*; cost after
re-learning < J* before the change; intro ranking feedback only > θ = 0.1 > θ = 0.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from glyco_guard.experiments import paper
from glyco_guard.experiments.case_study import run_until_windows, scenario_config


def checks(s: dict) -> dict:
    d = s.get("detection_windows_after_change")
    c = {
        "reduction>=60": s["cost_reduction_pct"] is not None and s["cost_reduction_pct"] >= 60,
        "fdsa<=15,θ*>0": bool(s["converged"]) and s["iterations_to_converge"] <= 15 and (s["theta_star"] or 0) > 0,
        "no_alarm_1-10": s["monitor_alarms_before_change"] == 0,
        "detect<=2": d is not None and d <= 2,
        "θre<θ*": s["theta_star_relearned"] is not None and s["theta_star_relearned"] < (s["theta_star"] or 0),
        "Jre<J*": s["cost_relearned"] is not None and s["cost_relearned"] < s["cost_filter_theta_star"],
        "intro_rank": bool(s.get("intro", {}).get("ranking_feedback_gt_theta01_gt_theta0")),
    }
    if "theta_star_within_10pct_of_sweep_min" in s:
        c["J(θ*)<=1.1min"] = s["theta_star_within_10pct_of_sweep_min"]
    return c


def issue14_checks(out: dict) -> dict:
    """Issue #14 lines on a `glyco-guard campaign` result (per group): seeds passing / required."""
    res = {}
    for name, g in out["groups"].items():
        seeds, pool = g["seeds"], g["pooled"]
        n = len(seeds)
        ratio = pool.get("ratio_to_ceiling")
        res[name] = {
            "fdsa_leaves_boundary_in_basin": (sum(bool(r["theta_star_in_basin"]) for r in seeds), 0.9 * n),
            "pooled_reduction_ge_90pct_of_ceiling": (ratio, 0.9),
            "no_false_alarm_1_10": (sum(r["monitor_alarms_before_change"] == 0 for r in seeds), 0.8 * n),
            "median_detection_delay_le_4": (pool.get("detection_delay_median"), 4),
            "relearned_cost_below_J_star": (sum(bool(r.get("cost_relearned_below_J_star")) for r in seeds), 0.8 * n),
        }
    return res


def from_campaign(path: Path) -> int:
    """Print the issue #14 acceptance lines of a campaign result (the runs themselves ran on Dask)."""
    out = json.loads(Path(path).read_text())
    for name, checks in issue14_checks(out).items():
        print(f"scenario {name} ({len(out['groups'][name]['seeds'])} seeds), pooled "
              f"{out['groups'][name]['pooled'].get('reduction_whole_run_pct')} % CI "
              f"{out['groups'][name]['pooled'].get('ci95')}, ceiling "
              f"{out['groups'][name]['pooled'].get('ceiling_reduction_pct')} %")
        for line, (value, need) in checks.items():
            ok = value is not None and (value <= need if line.startswith("median") else value >= need)
            print(f"  {line:40} {value!s:>10} (need {'<=' if line.startswith('median') else '>='} {need:g}): "
                  f"{'pass' if ok else 'FAIL'}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--from-campaign", type=Path, default=None,
                    help="OUT.json of `glyco-guard campaign`: print the issue #14 lines and exit")
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    ap.add_argument("--sweep", default=None)
    ap.add_argument("--out", default="/tmp/case_study_acceptance")
    a = ap.parse_args()
    if a.from_campaign:
        return from_campaign(a.from_campaign)
    sweep = json.loads(Path(a.sweep).read_text()) if a.sweep else None
    cfg = scenario_config(a.scenario)
    rows = []
    for seed in a.seeds:
        t0 = time.perf_counter()
        loop, tr, wall = run_until_windows(cfg, seed)
        s = paper.analyse(Path(a.out) / f"seed{seed}", cfg, seed, tr, loop.adaptor.history, wall,
                          "in-process (bench)", scenario=a.scenario, sweep=sweep, figures=False)
        s["wall_s"] = round(time.perf_counter() - t0, 1)
        rows.append((seed, s, checks(s)))
    names = list(rows[0][2])
    print(f"scenario {a.scenario}")
    print("| seed | θ* | it | J fb | J θ* | red % | alarms<chg | detect | θ re | J re | intro fb/0/0.1 | wall s | "
          + " | ".join(names) + " |")
    print("|" + " --- |" * (12 + len(names)))
    f = (lambda v, p=3: "–" if v is None else f"{v:.{p}f}")
    for seed, s, c in rows:
        i = s.get("intro", {})
        print(f"| {seed} | {f(s['theta_star'], 4)} | {s['iterations_to_converge']} | {f(s['cost_feedback_only'])} | "
              f"{f(s['cost_filter_theta_star'])} | {f(s['cost_reduction_pct'], 1)} | {s['monitor_alarms_before_change']} | "
              f"{s['detection_windows_after_change']} | {f(s['theta_star_relearned'], 4)} | {f(s['cost_relearned'])} | "
              f"{f(i.get('cost_feedback_only'), 2)}/{f(i.get('cost_theta_0'), 2)}/{f(i.get('cost_theta_0p1'), 2)} | "
              f"{s['wall_s']} | " + " | ".join("pass" if c[n] else "FAIL" for n in names) + " |")
    print("passes per line (of %d seeds): " % len(rows) +
          ", ".join(f"{n} {sum(r[2][n] for r in rows)}" for n in names))
    (Path(a.out) / "acceptance.json").write_text(json.dumps(
        [{"seed": seed, "checks": c, **{k: s[k] for k in paper.SUMMARY_KEYS if k in s}} for seed, s, c in rows],
        indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
