"""Failure policy of the predictive filter, one test per line of the module docstring."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from safety_filter_node.filter_config import FilterConfig
from safety_filter_node.predictive_filter import PredictiveFilter

THETA = 0.026


@pytest.fixture(scope="module")
def shared_filter(model):
    return PredictiveFilter(model, FilterConfig(deadline_ms=1e6, theta_min=-1.0))   # the tests use θ = -0.01


@pytest.fixture
def filt(shared_filter):
    """The module's filter as new: no plan, no injected fault, the default margin (built once: ~1 s)."""
    shared_filter.reset()
    shared_filter.inject_fault()
    shared_filter.set_theta(shared_filter.config.theta_default)
    return shared_filter


@pytest.fixture(scope="module")
def x_hot(model):
    """A state where u_d = 0.2 must be modified (plan not constant, so plan steps are visible)."""
    return model.steady_state(0.8)


def ok(r):
    return math.isfinite(r.u_applied) and 0.0 <= r.u_applied <= 1.0


def test_failure_walks_the_last_plan_then_conservative_then_recovers(filt, x_hot):
    good = filt.filter(x_hot, 0.2, -0.01)
    assert good.certified and good.modified
    plan = good.planned
    seen = []
    for _ in range(filt.N + 1):
        filt.inject_fault(fail=True)
        r = filt.filter(x_hot, 0.2, -0.01)
        assert ok(r) and not r.certified and r.failure == "injected solver failure"
        seen.append((r.fallback, r.u_applied))
    assert seen[:filt.N - 1] == [("plan", plan[j]) for j in range(1, filt.N)]
    assert seen[filt.N - 1:] == [("conservative", 1.0)] * 2
    r = filt.filter(x_hot, 0.2, -0.01)          # no sticky failure: clean on the next sample
    assert r.certified and r.fallback == "none" and r.u_applied == pytest.approx(good.u_applied, abs=1e-6)


def test_fresh_filter_failure_uses_fallback_input(model, x_hot):
    f = PredictiveFilter(model, FilterConfig(deadline_ms=1e6, fallback_input=0.9, theta_min=-1.0))
    f.inject_fault(fail=True)
    r = f.filter(x_hot, 0.2, THETA)
    assert r.fallback == "conservative" and r.u_applied == 0.9 and r.modified


def test_deadline_overrun_discards_answer_and_recovers(model, x_hot):
    f = PredictiveFilter(model, FilterConfig(deadline_ms=200.0, theta_min=-1.0))
    good = f.filter(x_hot, 0.2, -0.01)
    f.inject_fault(delay_ms=250.0)
    r = f.filter(x_hot, 0.2, -0.01)
    assert "deadline" in r.failure and r.fallback == "plan" and r.u_applied == good.planned[1]
    assert r.total_ms > 200.0 and not r.certified
    r = f.filter(x_hot, 0.2, -0.01)
    assert r.certified and r.fallback == "none"


def test_uncertified_u_d_never_passes(filt, x_hot):
    """u_d = 0.2 is not certifiable at x_hot; on failure the output is a plan element or 1.0."""
    filt.inject_fault(fail=True)
    r = filt.filter(x_hot, 0.2, THETA)
    assert r.u_applied != 0.2 and r.modified and r.fallback == "conservative"


@pytest.mark.parametrize("x_bad,u_d,theta,flag", [
    ("nan", 0.5, THETA, "x non-finite"),
    ("short", 0.5, THETA, "x has 3 entries"),
    ("ok", float("inf"), THETA, "u_d non-finite"),
    ("ok", 1.5, THETA, "u_d 1.5 outside"),
    ("ok", -0.1, THETA, "u_d -0.1 outside"),
    ("ok", "abc", THETA, "u_d not numeric"),
    ("ok", 0.5, float("nan"), "theta non-finite"),
    ("ok", 0.5, 7.0, "outside [theta_min, theta_max]"),
])
def test_invalid_inputs_are_flagged_not_raised(filt, x_hot, x_bad, u_d, theta, flag):
    x = {"ok": x_hot, "nan": np.r_[x_hot[:-1], np.nan], "short": x_hot[:3]}[x_bad]
    good = filt.filter(x_hot, 0.2, -0.01)
    r = filt.filter(x, u_d, theta)
    assert ok(r) and not r.certified and r.failure == "invalid input"
    assert any(flag in s for s in r.input_flags), r.input_flags
    assert r.fallback == "plan" and r.u_applied == good.planned[1]
    assert filt.filter(x_hot, 0.2, -0.01).certified


def test_set_theta_rejects_with_value_named(filt):
    with pytest.raises(ValueError, match="5.0"):
        filt.set_theta(5.0)
    with pytest.raises(ValueError, match="nan"):
        filt.set_theta(float("nan"))
    filt.set_theta(0.01)
    assert filt.filter(np.ones(22) * 2, 0.5).theta == [0.01]
    with pytest.raises(ValueError, match="theta_default"):
        FilterConfig.from_dict({"theta_default": 2.0, "theta_max": 1.0})


def test_record_is_auditable(filt, x_hot):
    d = filt.filter(x_hot, 0.2, -0.01).as_dict()
    for key in ("u_d", "u_applied", "delta_u", "modified", "max_slack", "predicted", "planned",
                "solver_status", "iterations", "solve_ms", "fallback", "theta", "input_flags"):
        assert key in d
    assert d["delta_u"] == pytest.approx(d["u_applied"] - 0.2)
    assert len(d["planned"]) == filt.N and len(d["predicted"]["q_glc_max"]) == filt.N


@pytest.mark.slow
def test_no_solver_failures_in_the_case_study_loop():
    """Regression: with a 1e-8 proximal term the SQP hit Maximum_Iterations_Exceeded on ~1 % of the
    calibrated case study's samples (44 certified fallbacks in a 6000-sample ROS run)."""
    from glyco_guard.params.config import load_config, scenario_file
    from glyco_guard.experiments.scenario_loop import build_loop
    cfg = load_config(scenario_file("paper"))
    cfg["safety_filter"]["deadline_ms"] = 1e4          # count solver failures, not machine load
    loop = build_loop(cfg, 1, use_adaptor=False, theta=0.0)
    tr = loop.run(600).arrays()       # at the old ~1 % rate, 600 samples pass with p = e^-6 = 0.25 %
    assert int(np.sum(tr["modified"])) > 60            # the filter was really working
    assert [f for f in tr["fallback"] if f not in ("none", "")] == []


def test_no_solver_failures_with_the_mismatch_estimate():
    """Regression: CasADi's qpOASES interface hot-starts every QP from the previous one's working
    set; after one failed homotopy the next hot starts kept failing, so `paper-robust` lost runs of
    consecutive samples to fallbacks (20 in these 600; bench/filter_qp_solver.py). The default QP
    solver keeps no state between solves."""
    from glyco_guard.params.config import load_config, scenario_file
    from glyco_guard.experiments.scenario_loop import build_loop
    cfg = load_config(scenario_file("paper-robust"))
    cfg["safety_filter"]["deadline_ms"] = 1e4          # count solver failures, not machine load
    loop = build_loop(cfg, 1, use_adaptor=False, theta=0.01)
    tr = loop.run(600).arrays()
    assert int(np.sum(tr["modified"])) > 60
    assert [f for f in tr["fallback"] if f not in ("none", "")] == []


def test_a_solve_does_not_depend_on_the_solves_before(model):
    """Failure policy line 4 (no sticky state): a problem that sqpmethod + qpOASES fails right after
    its predecessor (test/data/qp_hot_start_pair.json, captured from the ceiling's oracle run) is
    solved, and bit-identically to a new filter's answer, whatever was solved before."""
    from glyco_guard.params.config import load_config, scenario_file
    from safety_filter_node.params import filter_config_from_params
    pair = json.loads((Path(__file__).parent / "data" / "qp_hot_start_pair.json").read_text())["problems"]
    params = dict(load_config(scenario_file("paper-robust"))["safety_filter"], deadline_ms=1e6,
                  disturbance_estimate="oracle")
    used, fresh = (PredictiveFilter(model, filter_config_from_params(params)) for _ in range(2))
    answers = []
    for filt, problems in ((used, pair), (fresh, pair[1:])):
        for p in problems:
            filt.reset()
            answers.append(filt.filter(p["x"], p["u_d"], p["theta"], mismatch=p["mismatch"]))
    first, after, alone = answers
    assert first.iterations > 0 and after.iterations > 0       # real solves, not witnesses
    assert after.failure == "" and after.certified, after.failure
    assert (after.u_applied, after.planned, after.iterations, after.solver_status) == \
        (alone.u_applied, alone.planned, alone.iterations, alone.solver_status)


def test_a_zero_sqp_step_is_an_answer_not_a_failure(model):
    """sqpmethod + qrqp can stop with a zero step short of tol_du when the slack is active (the
    multipliers are ~1e8): test/data/qp_zero_step.json, sample 1130 of `paper` seed 1. That iterate
    solves its own QP, so it is the answer: certified, u = 1 (the least violation), no fallback.
    The captured case stops there when qrqp starts from zero multipliers; the filter's multiplier
    guess (the witness's active set) converges on it, to the same u."""
    p = json.loads((Path(__file__).parent / "data" / "qp_zero_step.json").read_text())
    warm = PredictiveFilter(model, FilterConfig(deadline_ms=1e6)).filter(p["x"], p["u_d"], p["theta"])
    assert warm.certified and warm.u_applied == pytest.approx(1.0, abs=1e-9)
    filt = PredictiveFilter(model, FilterConfig(deadline_ms=1e6))
    filt._warm_lam = False
    r = filt.filter(p["x"], p["u_d"], p["theta"])
    assert r.solver_status == "Search_Direction_Becomes_Too_Small"
    assert r.certified and r.fallback == "none" and r.u_applied == pytest.approx(1.0, abs=1e-9)
    assert r.max_slack > 0                                   # uncurable: the slack is active
    less = filt._eval(np.asarray(p["x"]), np.array([0.99, 1.0, 1.0]), np.array([p["theta"]]))[0]
    assert np.maximum(0.0, less[:, 1:]).sum() > sum(sum(v) for v in r.slack.values())


def test_a_guess_that_does_not_converge_cleanly_is_solved_again_from_zero_multipliers(model):
    """The multiplier guess only accelerates: when its attempt ends other than Solve_Succeeded the
    sample is solved as without it (same answer, bit for bit), and the wasted attempt is counted."""
    p = json.loads((Path(__file__).parent / "data" / "qp_zero_step.json").read_text())
    filt = PredictiveFilter(model, FilterConfig(deadline_ms=1e6))
    real = filt._solver_guess
    calls = []

    class NotConverged:                     # the real solver, its attempt reported as failed
        def __call__(self, **kw):
            calls.append(sorted(kw))
            return real(**kw)

        def stats(self):
            return dict(real.stats(), success=False, return_status="Maximum_Iterations_Exceeded")

    filt._solver_guess = NotConverged()
    r = filt.filter(p["x"], p["u_d"], p["theta"])
    ref = PredictiveFilter(model, FilterConfig(deadline_ms=1e6))
    ref._warm_lam = False
    r0 = ref.filter(p["x"], p["u_d"], p["theta"])
    assert len(calls) == 1 and "lam_x0" in calls[0]
    assert r.certified and r.u_applied == r0.u_applied and r.planned == r0.planned
    assert r.solver_status == r0.solver_status and r.iterations > r0.iterations
