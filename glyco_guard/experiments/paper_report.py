"""The case study's report.md (paper | this run | ceiling, with CIs) and the side-by-side report."""
from __future__ import annotations

import sys
from pathlib import Path

from glyco_guard.experiments.common import write_report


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


def write_case_report(out: Path, s: dict, cfg: dict, scenario: str) -> None:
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


def _monitor_text(s: dict) -> str:
    m = s.get("monitor")
    if not m:
        return "–"
    what = "mismatch estimate" if m["signal"] == "mismatch" else "cost"
    how = "±10 % band" if m["detector"] == "band" else f"{m['detector']}, α = {m['alpha']}, B = {m['baseline_windows']}"
    return f"{what}, {how}"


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
        ("the monitor tests", _monitor_text, "cost, ±10 % band"),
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
