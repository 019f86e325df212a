"""Issue #14: the paper-robust cost monitor (CUSUM of log window means, z clipped): its stated
per-window false-alarm probability on a stationary autocorrelated cost, and detection of a step."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from margin_adaptor_node.adaptor import AdaptorConfig
from margin_adaptor_node.monitor import MonitorConfig, check_window, cusum_threshold, welch_pvalue

ROBUST = MonitorConfig(detector="cusum", baseline_windows=4, alpha=0.01, scale="log", cusum_clip=2.0)
N = 48


def ar1_cost(rng, n, level=1.0, phi=0.6, sd=0.5):
    """Positive, skewed, autocorrelated cost: level·exp(y), y a stationary AR(1) (correlation time
    ~2.5 samples, short against the 12-sample batches, so batch means are nearly independent)."""
    e = rng.normal(0.0, sd * np.sqrt(1 - phi ** 2), n)
    y = np.empty(n)
    y[0] = rng.normal(0.0, sd)
    for i in range(1, n):
        y[i] = phi * y[i - 1] + e[i]
    return level * np.exp(y - sd ** 2 / 2)


def run(cfg, rng, windows=10, factor=1.0):
    """Windows to the first alarm (None: none within `windows`) after a baseline; the cost is
    multiplied by `factor` from the first monitored window on."""
    base = ar1_cost(rng, N * cfg.baseline_windows)
    prev = []
    for k in range(1, windows + 1):
        d = check_window(base, factor * ar1_cost(rng, N), cfg, prev)
        if d.triggered:
            return k
        prev.append(d.J_monitor)
    return None


@pytest.mark.parametrize("scale", ["linear", "log"])
def test_false_alarm_probability_on_stationary_ar1_cost_is_close_to_the_stated_alpha(scale):
    cfg = dataclasses.replace(ROBUST, scale=scale)
    rng = np.random.default_rng(11)
    runs = 500
    p = sum(run(cfg, rng) is not None for _ in range(runs)) / runs
    stated = 1 - (1 - cfg.alpha) ** cfg.cusum_horizon            # 0.096 over counts 1-10
    assert abs(p - stated) < 0.05, (p, stated)                      # binomial sd 0.013


def test_a_step_of_the_paper_size_is_detected_in_either_direction_within_a_few_windows():
    """A fresh statistic needs ceil(h / (clip - k)) windows however large the step (4 here): the
    price of clipping, which keeps one outlier window from alarming."""
    rng = np.random.default_rng(12)
    h = cusum_threshold(0.01, 0.5, 16, 4, 10, clip=2.0)
    floor = int(np.ceil(h / (2.0 - 0.5)))
    assert floor == 4
    for factor in (0.6, 1 / 0.6):                                   # the cut's ~40 % drop, and a rise
        delays = [run(ROBUST, rng, windows=20, factor=factor) for _ in range(200)]
        found = [d for d in delays if d is not None]
        assert len(found) >= 0.95 * len(delays)
        assert min(found) >= floor and np.median(found) <= floor, (factor, np.median(found))


def test_one_sided_tests_ignore_the_other_direction():
    rng = np.random.default_rng(13)
    up = dataclasses.replace(ROBUST, sides="up")
    down = dataclasses.replace(ROBUST, sides="down")
    assert all(run(up, rng, windows=10, factor=0.4) is None for _ in range(50))
    assert all(run(down, rng, windows=10, factor=0.4) is not None for _ in range(50))


def test_one_outlier_window_cannot_alarm_when_z_is_clipped():
    rng = np.random.default_rng(14)
    base = ar1_cost(rng, N * 4)
    spike = 20.0 * ar1_cost(rng, N)
    assert check_window(base, spike, dataclasses.replace(ROBUST, cusum_clip=0.0)).triggered
    d = check_window(base, spike, ROBUST)
    assert not d.triggered and d.statistic == pytest.approx(2.0 - ROBUST.cusum_k)
    # clipping is simulated in the threshold too: a lower h than without it, at the same alpha
    assert cusum_threshold(0.01, 0.5, 16, 4, 10, clip=2.0) < cusum_threshold(0.01, 0.5, 16, 4, 10)


def test_new_monitor_options_are_validated():
    AdaptorConfig.from_dict({"monitor": {"detector": "cusum", "baseline_windows": 4, "scale": "log",
                                         "sides": "down", "cusum_clip": 2.0}})
    for bad in ({"scale": "sqrt"}, {"sides": "left"}, {"cusum_clip": -1.0}):
        with pytest.raises(ValueError, match="monitor"):
            AdaptorConfig.from_dict({"monitor": {"detector": "cusum", "baseline_windows": 4, **bad}})


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 60), st.integers(2, 200), st.floats(-3, 3), st.floats(0.1, 10), st.integers(0, 2 ** 31))
def test_welch_pvalue_equals_scipys_welch_t_test(n_a, n_b, shift, scale, seed):
    """The monitor's Welch p-value (scipy.special.stdtr, no stats wrapper) is scipy.stats'."""
    from scipy import stats
    rng = np.random.default_rng(seed)
    a, b = rng.normal(shift, scale, n_a), rng.normal(0.0, 1.0, n_b)
    ref = stats.ttest_ind(a, b, equal_var=False).pvalue
    assert welch_pvalue(a, b) == pytest.approx(ref, rel=1e-9, abs=1e-300)
