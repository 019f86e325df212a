"""Violation cost monitor: does a window of cost samples at θ* still look like the baseline J*?

Two detectors, both stateless functions of (baseline samples, window samples) so the adaptor's persisted
state is just the two sample lists:
- "band" (the paper): alarm when |J_monitor − J*| > ρ_monitor·|J*|. The band ignores the noise of either
  mean, so its false-alarm rate is whatever ρ·J* / sd(J_monitor − J*) happens to give.
- "welch": two-sample Welch t-test of the window against the baseline samples; alarm when p < alpha.
  The false-alarm rate per window is alpha by construction (for roughly normal 48-sample means),
  whatever the noise level.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

DETECTORS = ("band", "welch")


@dataclass(frozen=True)
class MonitorConfig:
    n_monitor: int = 48        # samples per baseline and per monitor window
    rho_monitor: float = 0.1   # relative band half-width around J* (paper's detector and plots)
    detector: str = "band"     # one of DETECTORS
    alpha: float = 0.01        # significance level of the Welch detector


@dataclass(frozen=True)
class MonitorDecision:
    J_monitor: float
    band: tuple[float, float]   # (1 ∓ ρ)·J*, reported for plots whichever detector decides
    triggered: bool
    p_value: float | None       # Welch only

    def to_dict(self) -> dict:
        return {"J_monitor": self.J_monitor, "band": list(self.band), "triggered": self.triggered,
                "p_value": self.p_value}


def check_window(baseline, window, cfg: MonitorConfig) -> MonitorDecision:
    baseline = np.asarray(baseline, float)
    window = np.asarray(window, float)
    j_star, j_mon = float(np.mean(baseline)), float(np.mean(window))
    half = cfg.rho_monitor * abs(j_star)
    band = (j_star - half, j_star + half)
    if cfg.detector == "band":
        return MonitorDecision(j_mon, band, bool(abs(j_mon - j_star) > half), None)
    if cfg.detector == "welch":
        p = float(stats.ttest_ind(window, baseline, equal_var=False).pvalue)
        if not np.isfinite(p):  # both samples constant: any difference of the means is certain
            p = 0.0 if j_mon != j_star else 1.0
        return MonitorDecision(j_mon, band, bool(p < cfg.alpha), p)
    raise ValueError(f"detector: must be one of {DETECTORS}, got {cfg.detector!r}")
