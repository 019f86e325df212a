"""Paper Figs. 7-8: P feedback against the open-loop medium u0, from the u = 1 steady state.

Part 1 (noise-free): time until P_G0 stays within +-0.5 points of 35 % (paper: feedback within
50 min, open loop more than 500 min). Part 2: both strategies under 10 % relative input uncertainty
(and nothing else), with the average violation cost (paper Fig. 8).
"""
from __future__ import annotations

import numpy as np

from glyco_guard.loop.closed_loop import ClosedLoop, build_controller
from perfusion_sim.params import build_plant
from glyco_guard.params.config import load_config
from glyco_guard.experiments.common import (SAMPLE_MIN, add_common_arguments, minutes_to_band,
                                            plt, prepare_out, save_figure, write_report, write_summary)
from margin_adaptor_node.violation_cost import CostConfig
from perfusion_model.reactor import ReactorConfig, ReactorModel
from perfusion_model.operating_point import P_G0_OPT, Q_GLC_REF, U_NOMINAL

QUIET = {"state_noise": 0.0, "slow_noise": 0.0, "pg0_noise": 0.0, "input_delay_max_min": 0.0,
         "input_uncertainty": 0.0}


class OpenLoop:
    """The open-loop strategy: always the model's u0, whatever is measured."""

    def __init__(self, u0: float):
        self.u0 = u0

    def compute(self, p_g0: float) -> float:
        return self.u0


def add_arguments(parser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--samples", type=int, default=288, help="samples per run (5 min each)")
    parser.add_argument("--input-uncertainty", type=float, default=0.10)


def simulate(cfg: dict, seed: int, samples: int, input_uncertainty: float):
    plant_p, ctrl_p = cfg["perfusion_sim"], cfg["controller"]
    model = ReactorModel(ReactorConfig.from_dict(plant_p.get("reactor")))
    cost = CostConfig(q_glc_ref=float(plant_p["glycosylation"].get("q_ref", Q_GLC_REF)),
                      p_g0_opt=float(ctrl_p.get("p_g0_opt", P_G0_OPT)))
    runs = {}
    for noise_name, overrides in (("noise_free", QUIET),
                                  ("input_uncertainty", dict(QUIET, input_uncertainty=input_uncertainty))):
        for strategy in ("feedback", "openloop"):
            plant = build_plant(plant_p, seed, model=model, uncertainty_overrides=overrides, u_initial=1.0)
            controller = (build_controller(ctrl_p, seed, exploration=0.0) if strategy == "feedback"
                          else OpenLoop(float(ctrl_p.get("u0", U_NOMINAL))))
            runs[(noise_name, strategy)] = ClosedLoop(plant, controller, cost_config=cost).run(samples).arrays()
    return model, runs


def run(args) -> int:
    out = prepare_out(args.out)
    cfg = load_config(*args.config)
    model, runs = simulate(cfg, args.seed, args.samples, args.input_uncertainty)
    u0 = float(cfg["controller"].get("u0", U_NOMINAL))
    x0 = model.steady_state(u0)
    q0 = model.q_glc(x0)
    from perfusion_model.glycosylation import glycosylation_map
    g0 = glycosylation_map(cfg["perfusion_sim"].get("glycosylation"))
    fb_band = minutes_to_band(runs[("noise_free", "feedback")]["p_g0"])
    ol_band = minutes_to_band(runs[("noise_free", "openloop")]["p_g0"])
    ol_band_tight = minutes_to_band(runs[("noise_free", "openloop")]["p_g0"], band=0.1)
    fb_band_tight = minutes_to_band(runs[("noise_free", "feedback")]["p_g0"], band=0.1)
    warm = int(120 / SAMPLE_MIN)   # cost after the first 2 h (transient from u = 1 excluded)
    cost_fb = float(np.mean(runs[("input_uncertainty", "feedback")]["cost"][warm:]))
    cost_ol = float(np.mean(runs[("input_uncertainty", "openloop")]["cost"][warm:]))
    summary = {
        "seed": args.seed, "samples": args.samples,
        "q_glc_at_u0": q0, "p_g0_at_u0": float(g0(q0)), "u0": u0,
        "feedback_minutes_to_band": fb_band, "openloop_minutes_to_band": ol_band,
        "band_points": 0.5,
        "feedback_minutes_to_band_0p1": fb_band_tight, "openloop_minutes_to_band_0p1": ol_band_tight, "input_uncertainty": args.input_uncertainty,
        "cost_feedback_input_uncertainty": cost_fb, "cost_openloop_input_uncertainty": cost_ol,
        "cost_window_start_min": warm * SAMPLE_MIN,
        "paper": {"feedback_minutes_to_band": "< 50", "openloop_minutes_to_band": "> 500"},
    }
    write_summary(out, summary)

    t_h = runs[("noise_free", "feedback")]["t_min"] / 60
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for (noise, strat), color in ((("noise_free", "feedback"), "tab:red"),
                                  (("noise_free", "openloop"), "tab:blue")):
        r = runs[(noise, strat)]
        axes[0].plot(t_h, r["p_g0"], color=color, label=strat)
        axes[1].plot(t_h, r["u_applied"], color=color, label=strat)
    axes[0].axhline(P_G0_OPT, color="goldenrod", lw=2, label=f"P_G0,opt = {P_G0_OPT:g} %")
    axes[0].axhspan(P_G0_OPT - 0.5, P_G0_OPT + 0.5, color="goldenrod", alpha=0.15)
    axes[0].set_ylabel("P_G0 (%)")
    axes[0].set_title(f"From u = 1: feedback in {fb_band} min, open loop in {ol_band} min (+-0.5 pt)")
    axes[1].set_ylabel("u (low-glucose fraction)")
    axes[1].set_xlabel("time (h)")
    axes[0].legend()
    save_figure(fig, out, "fig7_openloop_vs_feedback_noise_free")

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for strat, color in (("feedback", "tab:red"), ("openloop", "tab:blue")):
        r = runs[("input_uncertainty", strat)]
        axes[0].plot(t_h, r["p_g0"], color=color, label=strat)
        axes[1].plot(t_h, r["cost"], color=color, label=f"{strat} (mean {np.mean(r['cost'][warm:]):.2f})")
    axes[0].axhline(P_G0_OPT, color="goldenrod", lw=2)
    axes[0].set_ylabel("P_G0 (%)")
    axes[0].set_title(f"{int(args.input_uncertainty * 100)} % relative input uncertainty")
    axes[1].set_ylabel("violation cost L_k")
    axes[1].set_xlabel("time (h)")
    axes[1].legend()
    save_figure(fig, out, "fig8_openloop_vs_feedback_input_uncertainty")

    write_report(out, "Open loop vs feedback (paper Figs. 7-8)", [
        f"Command: `{summary['command']}` (seed {args.seed}).", "",
        "| quantity | paper | this run |", "| --- | --- | --- |",
        f"| q_glc at u0 = {u0} (pmol/(cell day)) | {Q_GLC_REF:g} | {q0:.4f} |",
        f"| P_G0 at u0 (%) | {P_G0_OPT:g} | {g0(q0):.2f} |",
        f"| feedback: minutes to stay within +-0.5 pt of {P_G0_OPT:g} % | < 50 | {fb_band} |",
        f"| open loop: minutes to stay within +-0.5 pt | > 500 | {ol_band} |",
        f"| feedback / open loop within +-0.1 pt (min) | - | {fb_band_tight} / {ol_band_tight} |",
        f"| mean violation cost, feedback, {args.input_uncertainty:.0%} input uncertainty | (Fig. 8, low) | {cost_fb:.3f} |",
        f"| mean violation cost, open loop, same | (Fig. 8, high) | {cost_ol:.3f} |", "",
        "The paper states no band. With +-0.5 pt the open loop settles in "
        f"{ol_band} min (short of 'more than 500'); with +-0.1 pt in {ol_band_tight} min. The slow "
        "modes (tau ~ 1/D = 1 day) set it; see docs/paper_deviations.md.",
        "Figures: `fig7_openloop_vs_feedback_noise_free.png`, `fig8_openloop_vs_feedback_input_uncertainty.png`.",
    ])
    print(f"feedback {fb_band} min, open loop {ol_band} min to band; cost feedback {cost_fb:.3f}, "
          f"open loop {cost_ol:.3f}; wrote {out}")
    return 0
