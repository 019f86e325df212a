"""Replay cost-monitor detectors offline on a finished campaign's own cost series.

    .venv/bin/python bench/monitor_replay.py RUN_DIR [--scenario paper-robust] [--json FILE]
        [--reference key=value[,key=value]] [--variant NAME=key=value[,key=value] ...]

RUN_DIR holds a campaign's seed<N>.npz (per-sample cost of the filtered run and, from campaigns made
since `monitor.signal` exists, the filter's mismatch estimate told beside it) and
seed<N>_analysis/summary.json (change sample). The adaptor is a deterministic function of the costs
it is told (θ is put in force the sample it is requested), so feeding a seed's costs to an Adaptor
with the monitor the run used (the scenario's, changed by `--reference` if the campaign ran with
another one) reproduces the run's window history exactly (checked: the script fails if alarms or
detection differ from the summary). Variants are monitor overrides on top of the scenario's. Until the first window where a candidate's
decision differs from the run's, the trajectory does not depend on the detector, so the candidate's
decisions are exact there; after it the run would have re-learned (or not) and the candidate's
outcome is censored:
- alarms in counts 1-10: exact when the candidate alarms first or agrees;
- detection delay d after the change: exact if d <= the run's own detection (or the run never
  detected within its 10 post-change windows); otherwise "> d_run" (censored), and unknown when the
  run had a false alarm the candidate does not have (the run re-learned; the candidate would not).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np


from glyco_guard.experiments.campaign import parse_variant
from glyco_guard.experiments.case_study import scenario_config
from glyco_guard.experiments.scenario_loop import adaptor_config
from margin_adaptor_node.adaptor import Adaptor


def replay(cost, acfg, signal=None) -> list[dict]:
    """The adaptor's window history when told `cost` (and `signal`) with every request in force at once."""
    ad = Adaptor(acfg)
    signal = [None] * len(cost) if signal is None else signal
    for c, m in zip(cost, signal):
        ad.tell(float(c), ad.theta_request, signal=None if m is None else float(m))
    return ad.history["windows"]


def outcome(windows, change: int, valid_until: int | None = None) -> dict:
    """Alarms before the change and detection windows after it, from a window history; only
    windows closing at samples <= valid_until count (None: all)."""
    ws = [w for w in windows if valid_until is None or w["sample"] <= valid_until]
    before = [w for w in ws if w["sample"] <= change]
    after = [w for w in ws if w["sample"] > change]
    first_alarm = next((i + 1 for i, w in enumerate(before) if w["triggered"]), None)
    det = next((i + 1 for i, w in enumerate(after) if w["triggered"]), None)
    return {"false_alarm_count": first_alarm, "alarms_before": sum(w["triggered"] for w in before),
            "detection": det, "after_windows_seen": len(after)}


def candidate(cost, change, ref_windows, acfg, signal=None) -> dict:
    """A candidate's outcome on one seed, censored where its path leaves the run's (docstring)."""
    cw = replay(cost, acfg, signal)
    diverge = None
    for a, b in zip(ref_windows, cw):
        if a["sample"] != b["sample"] or a["triggered"] != b["triggered"]:
            diverge = min(a["sample"], b["sample"])
            break
    o = outcome(cw, change, diverge)
    ref = outcome(ref_windows, change)
    fa = o["false_alarm_count"] is not None
    if fa:
        det = "n/a"                     # alarmed before the change: re-learned, delay not comparable
    elif o["detection"] is not None:
        det = o["detection"]
    elif ref["false_alarm_count"] is not None:
        det = "unknown"                 # the run re-learned after its false alarm, the candidate would not
    elif ref["detection"] is None:
        det = None                      # the run stayed at θ* to the end: the candidate never alarmed
    else:
        det = f">{ref['detection']}"
    return {"false_alarm_1_10": fa, "first_false_alarm_count": o["false_alarm_count"], "detection": det,
            "diverged_at_sample": diverge}


def summarise(rows) -> dict:
    n = len(rows)
    ok = sum(not r["false_alarm_1_10"] for r in rows)
    exact = [r["detection"] for r in rows if isinstance(r["detection"], int)]
    undetected = sum(r["detection"] is None for r in rows)
    # median with undetected = inf and censored ">d" = d + 1 (a lower bound of the delay)
    vals = []
    for r in rows:
        d = r["detection"]
        if isinstance(d, int):
            vals.append(d)
        elif d is None:
            vals.append(np.inf)
        elif isinstance(d, str) and d.startswith(">"):
            vals.append(int(d[1:]) + 1)
    med = float(np.median(vals)) if vals else None
    return {"seeds": n, "no_false_alarm_1_10": ok, "detected_exact": len(exact),
            "undetected": undetected, "delay_median_lower_bound": med,
            "delay_values": [r["detection"] for r in rows]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--scenario", default="paper-robust", help="the scenario the campaign ran")
    ap.add_argument("--variant", nargs="*", default=[], help="NAME=monitor_key=value[,key=value]")
    ap.add_argument("--reference", default="", help="monitor key=value[,...] the run used, if not the scenario's")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    acfg = adaptor_config(scenario_config(a.scenario))
    run_cfg = dataclasses.replace(acfg, monitor=dataclasses.replace(
        acfg.monitor, **parse_variant("run=" + a.reference)[1]))
    seeds = sorted(int(p.stem[4:]) for p in a.run_dir.glob("seed*.npz"))
    data = {}
    for s in seeds:
        summ = json.loads((a.run_dir / f"seed{s}_analysis" / "summary.json").read_text())
        z = np.load(a.run_dir / f"seed{s}.npz")
        cost = z["cost_filter"]
        signal = z["mismatch_deviation_filter"] if "mismatch_deviation_filter" in z else None
        if signal is None and run_cfg.monitor.signal == "mismatch":
            raise SystemExit(f"seed {s}: the run's monitor watched the mismatch estimate, but "
                             f"{a.run_dir / f'seed{s}.npz'} has none (a campaign from before it was kept); "
                             "pass --reference signal=cost for a cost-monitor run")
        ref = replay(cost, run_cfg, signal)
        o = outcome(ref, summ["change_at_sample"])
        if (o["alarms_before"], o["detection"]) != (summ["monitor_alarms_before_change"],
                                                    summ["detection_windows_after_change"]):
            raise SystemExit(f"seed {s}: replay does not reproduce the run ({o} vs summary) - wrong scenario?")
        data[s] = (cost, summ["change_at_sample"], ref, signal)
    print(f"{len(seeds)} seeds replayed; the run's monitor reproduces every run exactly")
    out = {}
    variants = [("run", parse_variant("run=" + a.reference)[1]), ("scenario", {})] + [
        parse_variant(v) for v in a.variant]
    for name, ov in variants:
        mon = dataclasses.replace(acfg.monitor, **ov)
        cfg = dataclasses.replace(acfg, monitor=mon)
        rows = {s: candidate(c, ch, ref, cfg, m) for s, (c, ch, ref, m) in data.items()}
        sm = summarise(list(rows.values()))
        out[name] = {"monitor": dataclasses.asdict(mon), "per_seed": rows, **sm}
        print(f"{name:28} no FA 1-10 {sm['no_false_alarm_1_10']}/{sm['seeds']}  delay median >= "
              f"{sm['delay_median_lower_bound']}  per seed {sm['delay_values']}", flush=True)
    if a.json:
        a.json.write_text(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
