"""The case study's figures (paper Figs. 3-6 and the cost over time), from `paper.analyse`'s arrays."""
from __future__ import annotations

import numpy as np

from glyco_guard.experiments.common import SAMPLE_MIN, plt, save_figure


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


def figures(out, tr, cost, fb, cost_fb, hist, seg, idx_star, change_idx, rho, cc, sweep):
    n = len(cost)
    t = np.arange(n) * SAMPLE_MIN / 60
    th = np.asarray(tr["theta"], float)
    # Fig 3: θ and window means
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    _shade(axes[0], tr, n)
    axes[0].step(t, th, where="post", color="k")
    axes[0].set_ylabel("θ in force")
    _shade(axes[1], tr, n)
    # one Line2D per marker colour, not per point (a 6000-sample run has hundreds of points)
    pts = [((int(r["sample"]) - (len(r["J"]) - m - 1) * 48) * SAMPLE_MIN / 60, J)
           for r in hist.get("iterations", []) for m, J in enumerate(r["J"])]
    if pts:
        axes[1].plot(*zip(*pts), "o", color="tab:blue", ms=3)
    for triggered, colour in ((False, "tab:green"), (True, "tab:red")):
        ws = [(int(w["sample"]) * SAMPLE_MIN / 60, w["J_monitor"])
              for w in hist.get("windows", []) if bool(w["triggered"]) == triggered]
        if ws:
            axes[1].plot(*zip(*ws), "s", color=colour, ms=4)
    if change_idx is not None:
        for ax in axes:
            ax.axvline(change_idx * SAMPLE_MIN / 60, color="tab:purple", ls="--", lw=1)
    axes[1].set_ylabel("48-sample mean cost")
    axes[1].set_xlabel("time (h)")
    axes[0].set_title("θ adaptation (blue: learning, green: baseline/monitoring; dashed: disturbances x 0.7)")
    save_figure(fig, out, "fig3_theta_adaptation")
    # Fig 4: monitor windows with ±ρ·J* (and, for monitor.signal mismatch, the estimate it tests)
    wins = hist.get("windows", [])
    if wins:
        on_signal = all("S_monitor" in w for w in wins)
        fig, axes4 = plt.subplots(2 if on_signal else 1, 1, figsize=(9, 6 if on_signal else 3.5),
                                  sharex=True, squeeze=False)
        ax = axes4[0, 0]
        x = np.arange(1, len(wins) + 1)
        jm = [w["J_monitor"] for w in wins]
        lo = [w["band"][0] for w in wins]
        hi = [w["band"][1] for w in wins]
        ax.fill_between(x, lo, hi, step="mid", color="tab:green", alpha=0.2, label="±ρ·J*")
        ax.step(x, [w["J_star"] for w in wins], where="mid", color="tab:green", label="J*")
        ax.plot(x, jm, "o-", color="k", label="J_monitor")
        alarms = [(i + 1, w["J_monitor"]) for i, w in enumerate(wins) if w["triggered"]]
        if alarms:
            ax.plot(*zip(*alarms), "o", color="tab:red", ms=9, mfc="none")
        nb = sum(1 for w in wins if change_idx is None or int(w["sample"]) <= change_idx)
        ax.axvline(nb + 0.5, color="tab:purple", ls="--", label="disturbances x 0.7")
        ax.set_ylabel("cost")
        ax.legend(fontsize=8)
        if on_signal:
            ax.set_title("the alarm tests the filter's mismatch estimate (below), not the cost (above)",
                         fontsize=9)
            ax2 = axes4[1, 0]
            ax2.step(x, [w["S_star"] for w in wins], where="mid", color="tab:green", label="baseline mean")
            ax2.plot(x, [w["S_monitor"] for w in wins], "o-", color="k", label="window mean of |m̂ − 1|")
            sig_alarms = [(i + 1, w["S_monitor"]) for i, w in enumerate(wins) if w["triggered"]]
            if sig_alarms:
                ax2.plot(*zip(*sig_alarms), "o", color="tab:red", ms=9, mfc="none", label="alarm")
            ax2.axvline(nb + 0.5, color="tab:purple", ls="--")
            ax2.set_ylabel("mismatch estimate")
            ax2.legend(fontsize=8)
        axes4[-1, 0].set_xlabel("monitoring count")
        save_figure(fig, out, "fig4_monitor")
    # Fig 5: cost against θ (adaptor evaluations, + sweep)
    fig, ax = plt.subplots(figsize=(6, 4))
    for first, col in ((True, "tab:blue"), (False, "tab:orange")):
        pj = [(np.ravel(p)[0], J) for r in hist.get("iterations", []) if (int(r["episode"]) == 0) == first
              for p, J in zip(r["points"], r["J"])]
        if pj:
            ax.plot(*zip(*pj), "o", color=col, ms=4, alpha=0.7)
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
