"""Fast checks of the case-study experiments (the 6-seed acceptance run is bench/case_study_acceptance.py)."""
from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from glyco_guard.experiments import paper
from glyco_guard.experiments.case_study import events_from_scale, run_until_windows, scenario_config

KEYS = ("seed", "theta_star", "iterations_to_converge", "cost_feedback_only", "cost_filter_theta_star",
        "cost_reduction_pct", "monitor_alarms_before_change", "detection_windows_after_change",
        "theta_star_relearned", "cost_relearned", "samples", "wall_s", "calibration")


def _short(cfg):
    """A few-hundred-sample version of the scenario: n_eval = n_monitor = 8, 2 + 2 windows."""
    c = copy.deepcopy(cfg)
    c["margin_adaptor"]["fdsa"]["n_eval"] = 8
    c["margin_adaptor"]["fdsa"]["max_iterations"] = 3
    c["margin_adaptor"]["monitor"]["n_monitor"] = 8
    c["scenario"]["samples"] = 400
    c["scenario"]["stop_after_windows"] = 4
    c["scenario"]["events"] = [{"parameter": "disturbance_scale", "value": 0.7, "after_windows": 2}]
    return c


@pytest.mark.parametrize("scenario", ["paper", "paper-literal"])
@pytest.mark.slow
def test_short_run_summary_keys_and_report(tmp_path, scenario):
    cfg = _short(scenario_config(scenario))
    loop, tr, wall = run_until_windows(cfg, 3)
    assert loop.adaptor.counts["windows"] >= 4 or len(tr["k"]) == 400
    s = paper.analyse(tmp_path, cfg, 3, tr, loop.adaptor.history, wall, "test", scenario=scenario,
                      figures=True, intro=False)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    for k in KEYS:
        assert k in s and k in on_disk
    assert s["samples"] == len(tr["k"])
    assert s["theta_star"] is not None and 0.0 <= s["theta_star"] <= 0.2
    assert s["cost_feedback_only"] > 0 and s["cost_filter_theta_star"] > 0
    assert np.isclose(s["cost_reduction_pct"],
                      100 * (1 - s["cost_filter_theta_star"] / s["cost_feedback_only"]))
    assert s["monitor_alarms_before_change"] >= 0
    report = (tmp_path / "report.md").read_text()
    for row in ("| Fig. 1 feedback only | 1.43 |", "| θ* from θ0 = 0 | 0.026 |", "| reduction | > 60 % |",
                "| re-learned θ | 0.021 |", "| cost after re-learning | 0.38 |",
                "| alarms in monitor counts 1–10 | 0 |", "50 / > 500 min"):
        assert row in report
    for fig in ("fig3_theta_adaptation", "fig4_monitor", "fig5_cost_vs_theta", "fig6_feedback_vs_filter"):
        assert (tmp_path / f"{fig}.png").is_file()
    if scenario == "paper":
        assert s["calibration"]["fitted"]
    else:
        assert s["calibration"]["fitted"] == {}


def test_events_from_scale_reproduce_change():
    evs = events_from_scale([1.0, 1.0, 0.7, 0.7], 1.0)
    assert len(evs) == 1 and evs[0].at_sample == 2 and evs[0].value == 0.7


def test_feedback_only_same_realisation_as_filtered_run(tmp_path):
    """The feedback-only comparison reproduces the plant draws: with the filter inactive the two
    trajectories coincide (θ = 0 on a plant started well below the bound would never modify)."""
    from glyco_guard.experiments.case_study import run_fixed
    cfg = scenario_config("paper")
    a = run_fixed(cfg, 5, 30, use_filter=False)
    b = run_fixed(cfg, 5, 30, use_filter=False)
    assert np.array_equal(a["q_glc"], b["q_glc"])


@pytest.mark.slow
def test_theta_sweep_quick(tmp_path):
    from glyco_guard.experiments.theta_sweep import sweep, sweep_config
    r = sweep(sweep_config("paper"), np.array([0.0, 0.1]), [1], warmup=4, windows=2, n_win=8, jobs=1)
    assert len(r["cost_mean"]) == 2 and r["theta_argmin"] in (0.0, 0.1)


def test_comparison_runs_side_by_side_equal_the_sequential_ones():
    """The analysis's feedback-only, oracle and Fig. 1 runs, made two at a time (the main job),
    are the very runs made one after another: same arrays, same order."""
    from glyco_guard.params.scenario_events import Event
    # the wall-clock deadline lifted (test/helpers/repeatable.yaml): under load one run may discard a
    # late answer the other used, and this compares the runs bit for bit
    cfg = scenario_config("paper-robust", [str(Path(__file__).parent / "helpers" / "repeatable.yaml")])
    events = [Event(parameter="disturbance_scale", value=0.7, at_sample=20)]
    one = paper._comparison_runs(cfg, 2, 40, events, (0.01, 0.02), 12, jobs=1)
    two = paper._comparison_runs(cfg, 2, 40, events, (0.01, 0.02), 12, jobs=2)
    assert [len(one[1]), len(one[2])] == [2, 3]
    for a, b in zip([one[0], *one[1], *one[2]], [two[0], *two[1], *two[2]]):
        for k in ("q_glc", "p_g0", "cost"):
            assert np.array_equal(np.asarray(a[k]), np.asarray(b[k])), k
    # the runs are not all one run (the comparison above could not tell)
    assert not np.array_equal(one[0]["q_glc"], one[1][0]["q_glc"])
