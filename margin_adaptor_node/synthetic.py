"""A synthetic noisy violation cost with a known optimum, to tune the adaptor before it meets a plant.

J(θ) = J0 + κ_below·(θ − θ_opt)² for θ < θ_opt, J0 + κ_above·(θ − θ_opt)² above. One curvature cannot
match the paper's numbers: J* = 0.53 at θ_opt = 0.026 with J(0.1) ≈ 1.28 needs κ ≈ 137, while
J(0) ≈ 1.06 needs κ ≈ 784. The cost really is asymmetric (violations at λ = 10 below the optimum, the
gentler P_k penalty above), so each side gets its own κ and both points are matched.

Samples are gamma distributed (a cost is non-negative and right-skewed) with mean J(θ) and a constant
coefficient of variation chosen so that a 48-sample mean at the optimum has sd `window_sd` (≈ 0.02 in the
paper's Fig. 3 windows). A 30 % drop scales the whole curve, and so its noise, by 0.7.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .monitor import MonitorConfig, check_window


@dataclass(frozen=True)
class SyntheticCost:
    J0: float = 0.53
    theta_opt: float = 0.026
    kappa_below: float = 784.0   # (1.06 − 0.53) / 0.026²
    kappa_above: float = 137.0   # (1.28 − 0.53) / 0.074²
    window_sd: float = 0.02      # sd of a mean of n_window samples at θ_opt
    n_window: int = 48

    def mean(self, theta) -> float:
        d = np.atleast_1d(np.asarray(theta, float)) - self.theta_opt
        return float(self.J0 + np.sum(np.where(d < 0, self.kappa_below, self.kappa_above) * d ** 2))

    def sample(self, theta, rng: np.random.Generator, size=None):
        m = self.mean(theta)
        cv = self.window_sd * np.sqrt(self.n_window) / self.J0
        shape = 1.0 / cv ** 2
        return rng.gamma(shape, m / shape, size=size)

    def shifted(self, factor: float = 0.7, theta_opt: float = 0.021) -> "SyntheticCost":
        """The cost after the uncertainty shrinks: every value (and its noise) times factor."""
        return dataclasses.replace(self, J0=self.J0 * factor, theta_opt=theta_opt,
                                   kappa_below=self.kappa_below * factor,
                                   kappa_above=self.kappa_above * factor,
                                   window_sd=self.window_sd * factor)


def detector_trials(cost: SyntheticCost, theta: float, cfg: MonitorConfig, rng: np.random.Generator,
                    n_trials: int = 100, n_windows: int = 10, drop: float = 0.3, max_delay: int = 20) -> dict:
    """False alarms per 100 windows on a stationary stream, and detection delay after a drop of the mean.

    Each trial draws its own baseline of n_monitor samples at θ, then n_windows stationary windows (every
    alarm counts; the detectors are stateless so there is nothing to reset), then windows from the cost
    scaled by (1 − drop) until the first alarm (delay 1 = the first window after the change).
    """
    n = cfg.n_monitor
    dropped = cost.shifted(1.0 - drop, cost.theta_opt)
    alarms, delays = 0, []
    for _ in range(n_trials):
        baseline = cost.sample(theta, rng, n * cfg.baseline_windows)
        previous = []                     # window means since the baseline (cusum); reset by an alarm
        for _ in range(n_windows):
            d = check_window(baseline, cost.sample(theta, rng, n), cfg, previous)
            alarms += d.triggered
            previous = [] if d.triggered else previous + [d.J_monitor]
        delay = None
        for k in range(1, max_delay + 1):
            d = check_window(baseline, dropped.sample(theta, rng, n), cfg, previous)
            previous.append(d.J_monitor)
            if d.triggered:
                delay = k
                break
        delays.append(delay)
    found = [d for d in delays if d is not None]
    return {"detector": cfg.detector, "trials": n_trials, "windows": n_trials * n_windows,
            "false_alarms": int(alarms),
            "false_alarms_per_100_windows": 100.0 * alarms / (n_trials * n_windows),
            "detection_delay_mean": float(np.mean(found)) if found else None,
            "detection_delay_max": max(found) if found else None,
            "detected_within_2": sum(d <= 2 for d in found) / n_trials,
            "missed": n_trials - len(found)}


def run_scenario(adaptor, cost: SyntheticCost, rng: np.random.Generator, *, shift_after_windows: int = 10,
                 shifted: SyntheticCost | None = None, windows_after_relearn: int = 10,
                 max_samples: int = 20000, progress=None) -> dict:
    """Close the loop with an ideal filter (the requested θ is in force from the next sample on).

    After `shift_after_windows` monitor windows the cost switches to `shifted` (default: 30 % lower,
    optimum 0.021); the run ends `windows_after_relearn` windows after the next learning episode settles.
    Returns the θ in force and the cost for every sample and the sample index of the shift.
    """
    shifted = shifted if shifted is not None else cost.shifted()
    current, shift_sample, episodes_at_shift = cost, None, None
    in_force = adaptor.theta_request
    thetas, costs = [], []
    for k in range(max_samples):
        if shift_sample is None and adaptor.counts["windows"] >= shift_after_windows:
            current, shift_sample, episodes_at_shift = shifted, k, adaptor.counts["episodes"]
        value = float(current.sample(in_force, rng))
        thetas.append(in_force)
        costs.append(value)
        request = adaptor.tell(value, in_force)
        if request is not None:
            in_force = request
        if progress is not None and (k + 1) % 500 == 0:
            progress(k + 1, adaptor.status())
        if shift_sample is not None and adaptor.counts["episodes"] > episodes_at_shift \
                and adaptor.phase == "monitoring":
            episode = adaptor.counts["episodes"] - 1
            if sum(w["episode"] == episode for w in adaptor.history["windows"]) >= windows_after_relearn:
                break
    return {"theta": thetas, "cost": costs, "shift_sample": shift_sample}
