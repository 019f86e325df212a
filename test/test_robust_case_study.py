"""Issue #14: monitor detectors with a stated false-alarm rate on autocorrelated costs, block-bootstrap
CIs, the filter's mismatch estimate / oracle, and the ceiling's after-the-fact clip."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from margin_adaptor_node.adaptor import Adaptor, AdaptorConfig
from margin_adaptor_node.monitor import MonitorConfig, check_window, cusum_threshold
from glyco_guard.experiments.stats import paired_reduction, pooled_reduction


def held_cost(rng, n, mean=1.0, hold=12, sd_held=0.5, sd_white=0.3):
    """Cost with an hour-long held component (like the plant's mismatch): strongly autocorrelated."""
    held = np.repeat(rng.normal(0, sd_held, n // hold + 1), hold)[:n]
    return mean * (1.0 + held) + rng.normal(0, sd_white, n)


def false_alarm_rate(cfg, rng, runs=150, windows=10):
    alarms = total = 0
    for _ in range(runs):
        base = held_cost(rng, 48 * cfg.baseline_windows)
        prev = []
        for _ in range(windows):
            d = check_window(base, held_cost(rng, 48), cfg, prev)
            total += 1
            alarms += d.triggered
            prev = [] if d.triggered else prev + [d.J_monitor]
    return alarms / total


@pytest.mark.slow
def test_welch_breaks_on_autocorrelated_cost_batch_t_keeps_its_rate():
    rng = np.random.default_rng(0)
    welch = false_alarm_rate(MonitorConfig(detector="welch", baseline_windows=4), rng)
    batch = false_alarm_rate(MonitorConfig(detector="batch_t", baseline_windows=4, alpha=0.01), rng)
    assert welch > 0.10              # iid assumption: sd of the mean understated ~2x
    assert batch < 0.03              # stated 0.01; binomial sd over 1500 windows ≈ 0.0026


def test_cusum_threshold_holds_the_stated_rate_over_the_horizon_and_detects_a_persistent_shift():
    cfg = MonitorConfig(detector="cusum", baseline_windows=4, alpha=0.01)
    rng = np.random.default_rng(1)
    runs, early, delays = 400, 0, []
    for _ in range(runs):
        base = rng.normal(1.0, 2.0, 192)
        prev, alarm = [], False
        for _ in range(10):
            d = check_window(base, rng.normal(1.0, 2.0, 48), cfg, prev)
            prev.append(d.J_monitor)
            alarm |= d.triggered
        early += alarm
    p = early / runs
    assert 0.04 < p < 0.16            # stated: 1 - 0.99^10 = 0.096
    for _ in range(100):              # a 2-sd drop of the window mean (sd 2/sqrt(48))
        base = rng.normal(1.0, 2.0, 192)
        prev = []
        for k in range(1, 21):
            d = check_window(base, rng.normal(1.0 - 2 * 2.0 / np.sqrt(48), 2.0, 48), cfg, prev)
            prev.append(d.J_monitor)
            if d.triggered:
                delays.append(k)
                break
    assert np.median(delays) <= 4
    # a shorter baseline needs a higher threshold (J*'s error is shared by every window)
    assert cusum_threshold(0.01, 0.5, 4, 4) > cusum_threshold(0.01, 0.5, 16, 4) > cusum_threshold(0.01, 0.5, 32, 4)


def test_baseline_windows_lengthen_the_baseline_in_the_adaptor():
    cfg = AdaptorConfig.from_dict({"fdsa": {"n_eval": 4, "max_iterations": 1},
                                   "monitor": {"n_monitor": 24, "detector": "cusum",
                                               "baseline_windows": 3}})
    a = Adaptor(cfg)
    rng = np.random.default_rng(2)
    while a.phase != "monitoring":
        a.tell(float(rng.random()), a.theta_request)
    assert len(a.baseline) == 72
    with pytest.raises(ValueError, match="baseline_windows"):
        AdaptorConfig.from_dict({"monitor": {"detector": "cusum", "batch_len": 48}})


def test_block_bootstrap_ci_is_wider_than_iid_and_covers_the_true_reduction():
    rng = np.random.default_rng(3)
    covered, widths_block, widths_iid = 0, [], []
    for _ in range(60):
        fb = held_cost(rng, 1152, mean=1.0)
        f = 0.7 * held_cost(rng, 1152, mean=1.0)          # true reduction 30 %
        r = paired_reduction(f, fb, n_boot=400, seed=1)
        lo, hi = r["reduction_pct_ci95"]
        covered += lo <= 30.0 <= hi
        widths_block.append(hi - lo)
        it = paired_reduction(f, fb, block=1, n_boot=400, seed=1)["reduction_pct_ci95"]
        widths_iid.append(it[1] - it[0])
    assert covered >= 51                                  # ≥ 85 % of 60
    assert np.mean(widths_block) > 1.8 * np.mean(widths_iid)
    same = paired_reduction(fb, fb, n_boot=200)
    assert same["reduction_pct"] == 0 and same["reduction_pct_ci95"] == [0.0, 0.0]
    pooled = pooled_reduction([(0.5 * fb, fb), (fb, fb)], n_boot=200)
    assert pooled["reduction_pct"] == pytest.approx(25.0)
    assert pooled["reduction_pct_ci95"][0] < 25.0 < pooled["reduction_pct_ci95"][1]


# ------------------------------------------------------------------------------ filter estimate
def test_one_step_estimate_recovers_a_held_mismatch_and_oracle_with_ones_is_the_paper(model):
    from perfusion_model.reactor import STATE_GLC
    from perfusion_sim.simulator import PerfusionSimulator, UncertaintyConfig
    from safety_filter_node.filter_config import FilterConfig
    from safety_filter_node.predictive_filter import PredictiveFilter
    base = FilterConfig(deadline_ms=1e6)
    paper_f = PredictiveFilter(model, base)
    oracle_f = PredictiveFilter(model, dataclasses.replace(base, disturbance_estimate="oracle"))
    est_f = PredictiveFilter(model, dataclasses.replace(base, disturbance_estimate="one_step"))
    sim = PerfusionSimulator(uncertainty=UncertaintyConfig(
        state_noise=0.0, slow_noise=0.4, slow_noise_hold_min=1e4, pg0_noise=0.0, input_delay_max_min=0.0,
        measured_rate_includes_noise=False), seed=5, u_initial=0.857, model=model)
    meas = sim.measure()
    errors, same = [], []
    for k in range(6):
        u_d = 0.80
        r0 = paper_f.filter(meas.x, u_d, 0.0)
        r1 = oracle_f.filter(meas.x, u_d, 0.0, mismatch=np.ones(22))
        r2 = est_f.filter(meas.x, u_d, 0.0)
        same.append(r0.u_applied == r1.u_applied and r0.planned == r1.planned)
        if k >= 1:
            true = sim.current_mismatch()
            errors.append(abs(r2.mismatch[STATE_GLC] - true[STATE_GLC]))
        assert r2.estimate_ms > 0 and len(r2.mismatch) == 22
        meas = sim.step(r2.u_applied)
    assert all(same)
    assert max(errors) < 0.02 * abs(sim.current_mismatch()[STATE_GLC])
    bad = oracle_f.filter(meas.x, 0.8, 0.0)                  # oracle without m: flagged, fallback
    assert bad.fallback != "none" and any("mismatch" in f for f in bad.input_flags)
    with pytest.raises(ValueError, match="disturbance_estimate"):
        FilterConfig.from_dict({"disturbance_estimate": "kalman"})


def test_after_the_fact_clip_removes_every_violation_and_lowers_the_cost():
    from glyco_guard.experiments.case_study import cost_config, scenario_config
    from glyco_guard.experiments.ceiling import clipped_cost
    from margin_adaptor_node.violation_cost import violation_cost
    cfg = scenario_config("paper")
    cc = cost_config(cfg)
    q = np.array([1.5, 1.67, 1.9, 2.2])
    from perfusion_model.glycosylation import glycosylation_map
    g0 = glycosylation_map(cfg["perfusion_sim"].get("glycosylation"))
    p = np.array([float(g0(v)) for v in q]) + 0.3
    fb = {"q_glc": q, "p_g0": p}
    c = clipped_cost(fb, cfg)
    raw = np.asarray(violation_cost(q, p, cc), float)
    assert np.all(c[:2] == raw[:2])                       # at or below the bound: unchanged
    assert np.all(c[2:] < raw[2:])
    assert c[2] == pytest.approx(c[3])                    # both clipped to the same q and P_G0 shift


# ------------------------------------------------------------------------------ campaign plumbing
def test_campaign_parses_seed_ranges_and_variants():
    from glyco_guard.experiments.campaign import parse_seeds, parse_variant
    assert parse_seeds("1-3,7,2") == [1, 2, 3, 7]
    assert parse_seeds("1-20") == list(range(1, 21))
    with pytest.raises(ValueError):
        parse_seeds("5-1")
    assert parse_variant("c3=margin_adaptor.fdsa.consecutive=3,safety_filter.horizon=6") == (
        "c3", {"margin_adaptor.fdsa.consecutive": 3, "safety_filter.horizon": 6})
    assert parse_variant("base") == ("base", {})
    with pytest.raises(ValueError, match="dotted.path=value"):
        parse_variant("x=nonsense")


@pytest.mark.slow
def test_short_robust_case_study_has_cis_ceiling_and_side_by_side(tmp_path):
    from glyco_guard.params.config import load_config, scenario_file
    from glyco_guard.experiments import paper
    from glyco_guard.experiments.case_study import run_until_windows
    short = tmp_path / "short.yaml"
    short.write_text(SHORT_YAML)
    cfg = load_config(scenario_file("paper-robust"), short)
    cfg["scenario"]["ceiling_thetas"] = [0.0, 0.02]
    loop, tr, wall = run_until_windows(cfg, 2)
    s = paper.analyse(tmp_path / "robust", cfg, 2, tr, loop.adaptor.history, wall, "test",
                      scenario="paper-robust", figures=False, intro=False)
    for k in ("seed", "theta_star", "iterations_to_converge", "cost_feedback_only", "cost_filter_theta_star",
              "cost_reduction_pct", "monitor_alarms_before_change", "detection_windows_after_change",
              "theta_star_relearned", "cost_relearned", "reduction_whole_run_pct",
              "reduction_whole_run_pct_ci95", "ceiling_reduction_pct", "clip_reduction_pct"):
        assert k in s
    lo, hi = s["reduction_whole_run_pct_ci95"]
    assert lo <= s["reduction_whole_run_pct"] <= hi
    assert s["ceiling"]["oracle_theta_best"] in (0.0, 0.02)
    assert s["whole_run"]["samples"] == len(tr["k"]) // 12 * 12
    report = (tmp_path / "robust" / "report.md").read_text()
    assert "| quantity | paper | this run | ceiling on this plant |" in report
    assert "(oracle filter); clip" in report
    from glyco_guard.experiments.paper_report import side_by_side
    path = side_by_side(tmp_path, {"paper": s, "paper-robust": s})
    text = path.read_text()
    assert "| quantity | paper | `paper` | `paper-robust` |" in text and "ceiling on this plant" in text


SHORT_YAML = """
margin_adaptor:
  ros__parameters:
    fdsa: {n_eval: 6, max_iterations: 3}
    monitor: {n_monitor: 12, baseline_windows: 2}
scenario:
  ros__parameters:
    samples: 400
    stop_after_windows: 4
    events:
      - {parameter: disturbance_scale, value: 0.7, after_windows: 2}
"""


@pytest.mark.slow
def test_campaign_resumes_finished_runs_and_writes_the_out_keys(tmp_path):
    """A run finished earlier (run_case, the Dask task itself, called directly) is skipped: no
    cluster is started, and OUT carries the issue's per-seed and pooled keys."""
    import json
    from glyco_guard.experiments import campaign
    short = tmp_path / "short.yaml"
    short.write_text(SHORT_YAML.replace("samples: 400", "samples: 300") +
                     "    ceiling_thetas: [0.01]\n")
    run_dir = tmp_path / "c_runs" / "runs" / "paper-robust" / "base"
    rec = campaign.run_case("paper-robust", "base", {}, 4, str(run_dir), (str(short),))
    assert (run_dir / "seed4.json").is_file() and (run_dir / "seed4.npz").is_file()
    out = tmp_path / "c.json"
    rc = campaign.main(["--scenario", "paper-robust", "--seeds", "4", "--json", str(out),
                        "--out", str(tmp_path / "c_runs"), "--config", str(short)])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["runs_executed"] == 0 and d["runs_skipped"] == 1
    for k in campaign.SEED_KEYS:
        assert k in d["seeds"][0]
    assert d["seeds"][0]["reduction_whole_run_pct"] == pytest.approx(rec["reduction_whole_run_pct"])
    for k in ("reduction_whole_run_pct", "ceiling_reduction_pct", "ci95"):
        assert k in d["pooled"]
    assert 0 < rec["cpu_s"] and d["pooled"]["cpu_s_per_run_median"] == rec["cpu_s"]
    assert (tmp_path / "c_runs" / "report.md").is_file() and (tmp_path / "c_runs" / "fig_campaign.png").is_file()


def test_run_fixed_applies_the_same_events_to_every_run_that_shares_them():
    """The ceiling reuses the feedback-only run's event list for its oracle runs: an Event that
    fired in one run must fire again in the next (it once did not, and the oracle ran without the cut)."""
    from glyco_guard.loop.closed_loop import Event
    from glyco_guard.experiments.case_study import run_fixed, scenario_config
    cfg = scenario_config("paper")
    events = [Event(parameter="disturbance_scale", value=0.7, at_sample=5)]
    a = run_fixed(cfg, 1, 10, use_filter=False, events=events)
    b = run_fixed(cfg, 1, 10, use_filter=False, events=events)
    assert list(a["disturbance_scale"]) == list(b["disturbance_scale"])
    assert b["disturbance_scale"][-1] == 0.7 and b["disturbance_scale"][0] == 1.0
    assert np.array_equal(a["cost"], b["cost"])


# ------------------------------------------------------------- monitor signal: the mismatch estimate

_SIGNAL_CFG = {"fdsa": {"n_eval": 4, "max_iterations": 1},
               "monitor": {"n_monitor": 24, "detector": "cusum", "baseline_windows": 4, "scale": "log",
                           "cusum_clip": 2.0, "signal": "mismatch"}}


def _feed(a, n, cost_of, signal_of, rng):
    for _ in range(n):
        a.tell(cost_of(rng), a.theta_request, signal=signal_of(rng))


def test_mismatch_signal_alarms_on_a_disturbance_change_the_cost_does_not_show():
    rng = np.random.default_rng(4)
    a = Adaptor(AdaptorConfig.from_dict(_SIGNAL_CFG))
    cost = lambda r: float(r.gamma(4.0, 0.25))              # noqa: E731  the same cost throughout
    _feed(a, 8 + 96 + 10 * 24, cost, lambda r: float(r.gamma(50.0, 0.34 / 50)), rng)
    assert a.phase == "monitoring" and a.counts["alarms"] == 0 and a.counts["windows"] == 10
    assert len(a.baseline_signal) == len(a.baseline) == 96
    # disturbances × 0.7; z clipped at ±2 (k = 0.5): a fresh statistic needs ceil(h / 1.5) = 4 windows
    _feed(a, 4 * 24, cost, lambda r: float(r.gamma(50.0, 0.7 * 0.34 / 50)), rng)
    assert a.counts["alarms"] == 1 and a.phase != "monitoring"
    w = [w for w in a.history["windows"] if w["triggered"]][0]
    assert w["triggered"] and w["S_monitor"] < 0.8 * w["S_star"]
    assert abs(w["J_monitor"] - 1.0) < 0.3                      # J_monitor stays the cost's mean
    st = a.status()
    assert st["S_monitor"] == a.history["windows"][-1]["S_monitor"] and st["S_star"] > 0


def test_mismatch_signal_ignores_a_cost_change_and_the_cost_monitor_does_not():
    def run(signal):
        cfg = {**_SIGNAL_CFG, "monitor": {**_SIGNAL_CFG["monitor"], "signal": signal}}
        a = Adaptor(AdaptorConfig.from_dict(cfg))
        rng = np.random.default_rng(5)
        steady = lambda r: float(r.gamma(50.0, 0.34 / 50))  # noqa: E731
        _feed(a, 8 + 96 + 2 * 24, lambda r: float(r.gamma(4.0, 0.25)), steady, rng)
        _feed(a, 5 * 24, lambda r: float(r.gamma(4.0, 0.5)), steady, rng)          # cost doubles
        return a.counts["alarms"]
    assert run("mismatch") == 0 and run("cost") == 1


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), None, "0.3"])
def test_a_monitor_sample_without_a_finite_signal_is_counted_and_enters_no_window(bad):
    a = Adaptor(AdaptorConfig.from_dict(_SIGNAL_CFG))
    rng = np.random.default_rng(6)
    while a.phase == "learning":                       # learning does not need the signal
        a.tell(float(rng.random()), a.theta_request, signal=None)
    assert a.counts["rejected_signal"] == 0
    a.tell(0.5, a.theta_request, signal=0.3)
    assert a.tell(0.5, a.theta_request, signal=bad) is None
    assert a.counts["rejected_signal"] == 1 and len(a.window) == len(a.window_signal) == 1


def test_resume_with_the_mismatch_signal_makes_identical_decisions(tmp_path):
    cfg = AdaptorConfig.from_dict(_SIGNAL_CFG)
    rng = np.random.default_rng(7)
    n = 8 + 96 + 12 * 24
    cost = rng.gamma(4.0, 0.25, n)
    signal = np.concatenate([rng.gamma(50.0, 0.34 / 50, n - 60), rng.gamma(50.0, 0.2 / 50, 60)])
    signal[150] = np.nan                                # one sample without an estimate

    def run(a, lo, hi):
        return [a.tell(float(c), a.theta_request, signal=float(s)) for c, s in zip(cost[lo:hi], signal[lo:hi])]
    straight = Adaptor(cfg)
    reference = run(straight, 0, n)
    path = tmp_path / "state.json"
    first = Adaptor(cfg, path)
    part1 = run(first, 0, 211)                          # 211: mid-window
    del first
    resumed = Adaptor(cfg, path)
    assert resumed.window_signal and len(resumed.window_signal) == len(resumed.window)
    assert part1 + run(resumed, 211, n) == reference
    assert straight.counts["alarms"] == 1 and straight.counts["rejected_signal"] == 1
    assert resumed.history == json.loads(json.dumps(straight.history))


def test_a_state_file_without_the_new_signal_key_resumes(tmp_path):
    """A state written before `monitor.signal` existed holds the same configuration; another
    setting is still refused."""
    from margin_adaptor_node.adaptor import StateFileError
    cfg = AdaptorConfig()
    path = tmp_path / "state.json"
    a = Adaptor(cfg, path)
    a.tell(0.5, a.theta_request)
    payload = json.loads(path.read_text())
    del payload["config"]["monitor"]["signal"]
    path.write_text(json.dumps(payload))
    assert Adaptor(cfg, path).window == [0.5]
    payload["config"]["monitor"]["alpha"] = 0.02
    path.write_text(json.dumps(payload))
    with pytest.raises(StateFileError, match="different configuration"):
        Adaptor(cfg, path)
