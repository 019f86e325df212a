"""`glyco-guard experiment fdsa-synthetic`: the adaptor and both cost monitors on a synthetic noisy cost.

Tunes before a plant is involved: the cost has a known optimum (θ_opt = 0.026, J* = 0.53, matched to the
paper's J(0) ≈ 1.06 and J(0.1) ≈ 1.28 with one curvature per side) and drops 30 % after 10 monitor
windows (optimum 0.021). The whole learn → monitor → detect → re-learn run is repeated for each detector
with the same seed; the stationary false-alarm rate and the delay after the drop are measured separately
over many independent baselines, since a 10-window run can only show a handful of alarms.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from margin_adaptor_node.adaptor import Adaptor, AdaptorConfig
from margin_adaptor_node.monitor import DETECTORS, MonitorConfig
from margin_adaptor_node.synthetic import SyntheticCost, detector_trials, run_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--window-sd", type=float, default=0.02,
                        help="sd of a 48-sample cost mean at the optimum (paper Fig. 3: ~0.02-0.03)")
    parser.add_argument("--trials", type=int, default=100,
                        help="independent baselines (x10 windows) for the false-alarm / delay measurement")


def _episodes(adaptor: Adaptor, shift_sample, theta_opts) -> list[dict]:
    """Per learning episode: iterations, θ*, and the optimum of the cost it was learning on."""
    out = []
    for e in sorted({it["episode"] for it in adaptor.history["iterations"]}):
        its = [it for it in adaptor.history["iterations"] if it["episode"] == e]
        after = shift_sample is not None and its[0]["sample"] > shift_sample
        out.append({"episode": e, "iterations": len(its), "theta_star": its[-1]["theta_next"][0],
                    "theta_opt": theta_opts[after], "converged": its[-1]["converged"]})
    return out


def _run_detector(detector: str, cost: SyntheticCost, seed: int, trials: int) -> tuple[dict, dict]:
    config = AdaptorConfig(monitor=MonitorConfig(detector=detector))
    adaptor = Adaptor(config)

    def progress(k, status):
        print(f"  [{detector}] sample {k}: phase {status['phase']}, theta {status['theta_requested']:.4f}, "
              f"windows {status['counts']['windows']}, alarms {status['counts']['alarms']}", flush=True)

    run = run_scenario(adaptor, cost, np.random.default_rng(seed), progress=progress)
    windows = adaptor.history["windows"]
    before = [w for w in windows if w["sample"] <= run["shift_sample"]] if run["shift_sample"] else windows
    after = [w for w in windows if run["shift_sample"] and w["sample"] > run["shift_sample"]]
    delay = next((i + 1 for i, w in enumerate(after) if w["triggered"]), None)
    stationary = detector_trials(cost, cost.theta_opt, config.monitor, np.random.default_rng(seed + 1000),
                                 n_trials=trials)
    episodes = _episodes(adaptor, run["shift_sample"], (cost.theta_opt, cost.shifted().theta_opt))
    result = {
        "episodes": episodes,
        "theta_final": adaptor.status()["theta_star"],
        "iterations": [e["iterations"] for e in episodes],
        "false_alarms": sum(w["triggered"] for w in before),          # in the 10 pre-shift windows
        "false_alarms_after_relearn": sum(w["triggered"] for w in after[delay or 0:]),
        "detection_delay_windows": delay,
        "stationary_trials": stationary,
        "counts": adaptor.counts,
    }
    return result, {"adaptor": adaptor, **run}


def _plot(path: Path, detector: str, trace: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    adaptor = trace["adaptor"]
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(9, 9))
    ax1.plot(np.arange(len(trace["theta"])), trace["theta"], lw=1, label="θ in force")
    for it in adaptor.history["iterations"]:
        ax1.plot(it["sample"], it["theta_next"][0], "k.", ms=4)
    if trace["shift_sample"] is not None:
        ax1.axvline(trace["shift_sample"], color="r", ls=":", label="30 % cost drop")
    ax1.set(xlabel="sample", ylabel="θ", title=f"θ over samples (detector: {detector})")
    ax1.legend(loc="upper right", fontsize=8)
    its = adaptor.history["iterations"]
    ax2.plot(np.arange(1, len(its) + 1), [it["theta_next"][0] for it in its], "o-")
    for i, it in enumerate(its):
        if it["j"] == 1 and i:
            ax2.axvline(i + 0.5, color="grey", ls=":")
    ax2.set(xlabel="FDSA iteration (all episodes; dotted = re-learning restarts at j = 1)", ylabel="θ_{j+1}")
    ws = adaptor.history["windows"]
    x = np.arange(1, len(ws) + 1)
    ax3.plot(x, [w["J_monitor"] for w in ws], "o-", label="J_monitor")
    ax3.step(x, [w["band"][0] for w in ws], "r--", where="mid", label="(1 ± ρ)·J*")
    ax3.step(x, [w["band"][1] for w in ws], "r--", where="mid")
    trig = [i for i, w in enumerate(ws) if w["triggered"]]
    ax3.plot(x[trig], [ws[i]["J_monitor"] for i in trig], "rx", ms=10, label="alarm")
    ax3.set(xlabel="monitor window", ylabel="mean cost")
    ax3.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    cost = SyntheticCost(window_sd=args.window_sd)
    shifted = cost.shifted()
    detectors = {}
    for detector in DETECTORS:
        print(f"fdsa-synthetic seed {args.seed}: detector {detector}", flush=True)
        result, trace = _run_detector(detector, cost, args.seed, args.trials)
        detectors[detector] = result
        _plot(out / f"fdsa_{detector}.png", detector, trace)
    paper = detectors["band"]
    summary = {
        "seed": args.seed,
        "cost": {"J0": cost.J0, "kappa_below": cost.kappa_below, "kappa_above": cost.kappa_above,
                 "window_sd": cost.window_sd, "J_at_0": cost.mean(0.0), "J_at_0.1": cost.mean(0.1),
                 "drop": 0.3, "theta_opt_after_drop": shifted.theta_opt},
        "theta_opt": [e["theta_opt"] for e in paper["episodes"]],
        "theta_final": [e["theta_star"] for e in paper["episodes"]],
        "iterations": paper["iterations"],
        "false_alarms": {d: r["false_alarms"] for d, r in detectors.items()},
        "false_alarms_per_100_windows": {d: r["stationary_trials"]["false_alarms_per_100_windows"]
                                         for d, r in detectors.items()},
        "detection_delay_windows": {d: r["detection_delay_windows"] for d, r in detectors.items()},
        "detectors": detectors,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    lines = [f"# FDSA adaptor on a synthetic cost (seed {args.seed})", "",
             f"Cost: J(θ) = {cost.J0} + κ·(θ − {cost.theta_opt})², κ = {cost.kappa_below} below / "
             f"{cost.kappa_above} above the optimum (J(0) = {cost.mean(0.0):.2f}, J(0.1) = "
             f"{cost.mean(0.1):.2f}); 48-sample mean sd {cost.window_sd}. After 10 monitor windows the "
             f"cost drops 30 % and the optimum moves to {shifted.theta_opt}.", "",
             "| detector | iterations per episode | θ* per episode | false alarms (10 pre-drop windows) | "
             "false alarms / 100 windows (stationary) | delay after drop (windows) | mean delay (trials) |",
             "|---|---|---|---|---|---|---|"]
    for d, r in detectors.items():
        st = r["stationary_trials"]
        lines.append(f"| {d} | {r['iterations']} | {[round(e['theta_star'], 4) for e in r['episodes']]} | "
                     f"{r['false_alarms']} | {st['false_alarms_per_100_windows']:.1f} "
                     f"({st['windows']} windows) | {r['detection_delay_windows']} | "
                     f"{st['detection_delay_mean']} |")
    lines += ["", "Re-learning restarts the gains at j = 1 from θ*; a 0.005 move of the optimum gives "
              "first steps a_1·|DJ| of the order of ρ_learning, so re-learning often stops after one "
              "iteration close to the old θ*.", "",
              "Plots: " + ", ".join(f"`fdsa_{d}.png`" for d in detectors), ""]
    (out / "report.md").write_text("\n".join(lines))
    print(f"wrote {out / 'summary.json'}, {out / 'report.md'}")
    return 0
