"""Violation cost monitor: does a window of cost samples at θ* still look like the baseline J*?

Two detectors, both stateless functions of (baseline samples, window samples) so the adaptor's persisted
state is just the two sample lists:
- "band" (the paper): alarm when |J_monitor − J*| > ρ_monitor·|J*|. The band ignores the noise of either
  mean, so its false-alarm rate is whatever ρ·J* / sd(J_monitor − J*) happens to give.
- "welch": two-sample Welch t-test of the window against the baseline samples; alarm when p < alpha.
  The false-alarm rate per window is alpha by construction (for roughly normal 48-sample means),
  whatever the noise level — but only for independent samples: the cost is autocorrelated over about
  an hour (the plant-model mismatch is held 60 min), so the sample variance understates the variance
  of a 48-sample mean and Welch's stated α does not hold on the plant.
- "batch_t" (issue #14): the baseline is cut into batches of `batch_len` samples (1 h) whose means are
  close to independent; the variance of a window mean is estimated from the baseline's batch means
  (batch-means variance), and the window is tested against J* with a t statistic on
  n_batches − 1 degrees of freedom: alarm when the two-sided p < alpha. The per-window false-alarm
  probability is alpha as long as the batch means are independent.
- "cusum" (issue #14): a two-sided CUSUM of the standardised window means z_w = (J_w − J*)/sd, sd from
  the same batch-means estimate (inflated by the noise of J* itself), S± = max(0, S± ± z − k); alarm
  when S+ or S− > h. h is set from the user's stationary false-alarm rate alpha per window
  over the first `cusum_horizon` windows after a baseline (P(any alarm) = 1 − (1 − alpha)^horizon),
  simulated for independent batch means with J* and the sd estimated from the baseline as the
  detector does (`cusum_threshold`); a persistent small shift is
  accumulated over windows instead of having to show in one. The statistic restarts with every
  baseline (the window means since it are passed in as `previous`).
Options of batch_t and cusum (issue #14, second round): `scale: log` tests log J (a relative change,
sd(log J) ≈ sd/J*): the disturbance scale multiplies the cost, and window means of this non-negative
cost are right-skewed; `sides: down | up` alarm on one direction only (default both: the paper's cut
lowers the cost, a stale margin under larger disturbances raises it); `cusum_clip` clips each
window's z to ±clip (a winsorised CUSUM, simulated in the threshold too), so one bad window cannot
alarm alone — a fresh statistic then needs ceil(h / (clip − k)) windows.
`signal` (issue #14, fifth round): what the windows average. "cost" (the paper): the violation cost.
"mismatch": the filter's one-step plant-model mismatch estimate as mean |m̂ − 1| over the states
(`mismatch_deviation`; needs the filter's `disturbance_estimate: one_step`): it scales with the
disturbance level itself, so the paper's 30 % cut moves its log window mean by ≈ 6 window sd where the
cost moves ≈ 1 (bench/monitor_signal.py), and it does not carry the cost's day-long slow modes.
FDSA and J* always use the cost; only the alarm decision reads the signal.
Use `baseline_windows` > 1 with these two: the sd is estimated from n_batches = baseline_windows ·
n_monitor / batch_len batch means, and one 48-sample baseline gives only 4 (3 degrees of freedom).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

DETECTORS = ("band", "welch", "batch_t", "cusum")
SCALES = ("linear", "log")
SIDES = ("both", "down", "up")
SIGNALS = ("cost", "mismatch")


@dataclass(frozen=True)
class MonitorConfig:
    n_monitor: int = 48        # samples per baseline and per monitor window
    rho_monitor: float = 0.1   # relative band half-width around J* (paper's detector and plots)
    detector: str = "band"     # one of DETECTORS
    alpha: float = 0.01        # Welch / batch_t: per-window false-alarm probability; cusum: 1/ARL0
    baseline_windows: int = 1  # baseline length in monitor windows (1 = the paper's one window)
    batch_len: int = 12        # batch_t / cusum: samples per batch (12 = 1 h)
    cusum_k: float = 0.5       # cusum reference value, in sd of a window mean
    cusum_horizon: int = 10    # cusum: alpha holds per window over this many windows after a baseline
    scale: str = "linear"      # batch_t / cusum: test J (linear) or log J (log: a relative change)
    sides: str = "both"        # batch_t / cusum: alarm on a change either way, or only down / up
    cusum_clip: float = 0.0    # cusum: each window's z clipped to ±clip (0: off), so one outlier window cannot alarm alone
    signal: str = "cost"       # what the alarm tests: the violation cost or the filter's mismatch estimate


@dataclass(frozen=True)
class MonitorDecision:
    J_monitor: float
    band: tuple[float, float]   # (1 ∓ ρ)·J*, reported for plots whichever detector decides
    triggered: bool
    p_value: float | None       # Welch / batch_t
    statistic: float | None = None   # batch_t: t; cusum: max(S+, S-)

    def to_dict(self) -> dict:
        return {"J_monitor": self.J_monitor, "band": list(self.band), "triggered": self.triggered,
                "p_value": self.p_value, "statistic": self.statistic}


def mismatch_deviation(m) -> float:
    """mean |m − 1| over the states of a one-step mismatch estimate (NaN when there is none)."""
    try:
        a = np.asarray(m, float).ravel()
    except (TypeError, ValueError):
        return math.nan
    if a.size == 0 or not np.all(np.isfinite(a)):
        return math.nan
    return float(np.mean(np.abs(a - 1.0)))


def band_of(j_star: float, rho: float) -> tuple[float, float]:
    """(1 ∓ ρ)·J*: the paper's band, reported for plots whichever detector decides."""
    half = rho * abs(j_star)
    return (j_star - half, j_star + half)


def _siegmund_arl(k: float, h: float) -> float:
    """One-sided CUSUM ARL for N(0, 1) increments with reference k (Siegmund's approximation)."""
    b = h + 1.166
    if k == 0:
        return b * b
    return (math.exp(2 * k * b) - 2 * k * b - 1) / (2 * k * k)


@functools.lru_cache(maxsize=64)
def cusum_threshold(alpha: float, k: float, n_base_batches: int = 0, window_batches: int = 4,
                    horizon: int = 10, reps: int = 20000, seed: int = 12345, sides: int = 2,
                    clip: float = 0.0) -> float:
    """h that gives a per-window false-alarm probability alpha on a stationary cost.

    n_base_batches = 0: J* and the sd known; h from Siegmund's approximation for a two-sided ARL0
    of 1/alpha windows. Otherwise simulated for the detector as it runs: J* and the sd estimated
    from n_base_batches independent batch means, windows of window_batches batch means, and h set
    so that P(an alarm within the first `horizon` windows after the baseline) = 1 − (1 − alpha)^horizon.
    The run-length target matters: J*'s error is common to every window of a run and a CUSUM
    accumulates it, so the run length is very skewed (a bad J* alarms early, a good one rarely);
    an h chosen for a mean ARL0 of 1/alpha gives 26 % of runs an alarm within 10 windows at
    alpha = 0.01 with 16 batches. sides: 2 (S+ and S-) or 1 (one of them; the same h for either by
    symmetry). Deterministic (fixed seed), cached."""
    if n_base_batches <= 0:
        target = sides / alpha
        lo, hi = 0.0, 50.0
        for _ in range(100):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if _siegmund_arl(k, mid) < target else (lo, mid)
        return (lo + hi) / 2
    rng = np.random.default_rng(seed)
    base = rng.standard_normal((reps, n_base_batches))
    j_star = base.mean(axis=1, keepdims=True)
    sd = base.std(axis=1, ddof=1, keepdims=True) / math.sqrt(window_batches)
    sd = sd * math.sqrt(1.0 + window_batches / n_base_batches)
    z = (rng.standard_normal((reps, horizon)) / math.sqrt(window_batches) - j_star) / sd
    if clip > 0:
        z = np.clip(z, -clip, clip)
    sp = np.zeros(reps)
    sm = np.zeros(reps)
    peak = np.zeros(reps)
    for t in range(horizon):
        sp = np.maximum(0.0, sp + z[:, t] - k)
        sm = np.maximum(0.0, sm - z[:, t] - k)
        peak = np.maximum(peak, np.maximum(sp, sm) if sides == 2 else sp)
    return float(np.quantile(peak, (1.0 - alpha) ** horizon))


def window_mean_sd(baseline, n_window: int, batch_len: int) -> tuple[float, int]:
    """(sd of an n_window-sample mean, number of batches) from the baseline's batch means."""
    nb = len(baseline) // batch_len
    if nb < 2:
        raise ValueError(f"baseline of {len(baseline)} samples has fewer than 2 batches of {batch_len}")
    means = np.asarray(baseline[:nb * batch_len], float).reshape(nb, batch_len).mean(axis=1)
    var_batch = float(np.var(means, ddof=1))
    return math.sqrt(var_batch * batch_len / n_window), nb


def welch_pvalue(a, b) -> float:
    """Two-sided Welch t-test p-value, as scipy.stats.ttest_ind(equal_var=False) gives it, from
    scipy.special.stdtr: the stats wrapper costs ~3 ms a call and ~1-3 s to import."""
    from scipy.special import stdtr
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    se2 = va + vb
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (np.mean(a) - np.mean(b)) / np.sqrt(se2)
        df = se2 ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    return float(2.0 * stdtr(df, -abs(t)))


def check_window(baseline, window, cfg: MonitorConfig, previous=()) -> MonitorDecision:
    """previous: the means of the windows checked since this baseline (cusum only)."""
    baseline = np.asarray(baseline, float)
    window = np.asarray(window, float)
    j_star, j_mon = float(np.mean(baseline)), float(np.mean(window))
    band = band_of(j_star, cfg.rho_monitor)
    if cfg.detector == "band":
        return MonitorDecision(j_mon, band, bool(abs(j_mon - j_star) > cfg.rho_monitor * abs(j_star)), None)
    if cfg.detector == "welch":
        p = welch_pvalue(window, baseline)
        if not np.isfinite(p):  # both samples constant: any difference of the means is certain
            p = 0.0 if j_mon != j_star else 1.0
        return MonitorDecision(j_mon, band, bool(p < cfg.alpha), p)
    if cfg.detector in ("batch_t", "cusum"):
        sd_w, nb = window_mean_sd(baseline, len(window), cfg.batch_len)
        # J* is itself a mean of len(baseline) samples: its variance adds to that of the difference
        sd = sd_w * math.sqrt(1.0 + len(window) / len(baseline))

        def z_of(j):
            """z of a window mean; log scale: a relative change, sd(log J) ≈ sd/J* (delta
            method), j floored at 1e-3·J* so z stays finite."""
            if sd <= 0:
                return 0.0 if j == j_star else math.copysign(1e6, j - j_star)
            if cfg.scale == "log" and j_star > 0:
                return j_star * math.log(max(j, 1e-3 * j_star) / j_star) / sd
            return (j - j_star) / sd

        up, down = cfg.sides in ("both", "up"), cfg.sides in ("both", "down")
        if cfg.detector == "batch_t":
            t = z_of(j_mon)
            tail = abs(t) if cfg.sides == "both" else (t if up else -t)
            from scipy.special import stdtr
            p = float(stdtr(nb - 1, -tail)) * (2 if cfg.sides == "both" else 1)
            return MonitorDecision(j_mon, band, bool(p < cfg.alpha), p, t)
        h = cusum_threshold(cfg.alpha, cfg.cusum_k, nb, max(1, len(window) // cfg.batch_len),
                            cfg.cusum_horizon, sides=2 if cfg.sides == "both" else 1, clip=cfg.cusum_clip)
        sp = sm = 0.0
        for j in list(previous) + [j_mon]:
            z = z_of(float(j))
            if cfg.cusum_clip > 0:
                z = min(max(z, -cfg.cusum_clip), cfg.cusum_clip)
            sp, sm = max(0.0, sp + z - cfg.cusum_k) * up, max(0.0, sm - z - cfg.cusum_k) * down
        stat = max(sp, sm)
        return MonitorDecision(j_mon, band, bool(stat > h), None, stat)
    raise ValueError(f"detector: must be one of {DETECTORS}, got {cfg.detector!r}")
