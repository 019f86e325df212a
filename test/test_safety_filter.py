"""Predictive filter: prediction model, pass-through, minimality against an independent search,
and the slack-active (uncurable violation) case. Real CasADi solvers throughout."""
import functools
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from controller_node.p_controller import PController, PControllerConfig
from perfusion_model.reactor import MINUTES_PER_DAY, N_STATES
from perfusion_sim.simulator import PerfusionSimulator, UncertaintyConfig
from safety_filter_node.filter_config import FilterConfig
from safety_filter_node.predictive_filter import PredictiveFilter

Q_REF = 1.67
THETA = 0.026
WIDE_THETA = {"theta_min": -1.0, "theta_max": 1.0}   # the tests probe margins beyond the deployed [0, 0.2]


@pytest.fixture(scope="module")
def filt(model):
    return PredictiveFilter(model, FilterConfig(deadline_ms=1e6, **WIDE_THETA))


@pytest.fixture(scope="module")
def plant_states(model):
    """States visited by the noisy plant under the explorative P controller."""
    sim = PerfusionSimulator(uncertainty=UncertaintyConfig(), seed=3, u_initial=0.857, model=model)
    ctrl = PController(PControllerConfig(exploration=0.05), seed=3)
    meas, out = sim.measure(), []
    for k in range(120):
        meas = sim.step(ctrl.compute(meas.p_g0))
        if k % 4 == 0:
            out.append(meas.x)
    return out


@functools.lru_cache(maxsize=None)
def _rollout_fn(model, n):
    """CasADi Function (x, plan of n) -> q_glc at i = 1..n: the same step and rate Functions the
    reference loop called sample by sample, chained once and cached (bit-identical values)."""
    step = model.rk4_function(10, "indep")
    ones, dt = ca.DM.ones(N_STATES), 5.0 / MINUTES_PER_DAY
    x0, U = ca.MX.sym("x", N_STATES), ca.MX.sym("U", n)
    x, q = x0, []
    for i in range(n):
        x = step(x, U[i], ones, dt)
        q.append(model.rates_fn(x, ones)[0])
    return ca.Function("rollout_q", [x0, U], [ca.vertcat(*q)])


def rollout_q(model, x, plan):
    """Independent forward simulation (plant-style 0.5-min RK4 steps), q_glc at i = 1..N."""
    return np.array(_rollout_fn(model, len(plan))(x, np.asarray(plan, dtype=float))).ravel()


def feasible_u0(model, x, u0, n, theta=THETA):
    """Is there a continuation after u0 that keeps q_glc <= q_ref - theta? (best one: u_i = 1)."""
    return bool(np.all(rollout_q(model, x, [u0] + [1.0] * (n - 1)) <= Q_REF - theta + 1e-9))


def closest_feasible_u0(model, x, u_d, n, theta):
    """Bisection on u0 between u_d and 1 (q_glc falls with u, so the feasible u0 set is [u*, 1])."""
    if feasible_u0(model, x, u_d, n, theta):
        return u_d
    lo, hi = u_d, 1.0
    for _ in range(17):                 # 2**-17 < 1e-5: ten times finer than the test's 1e-4
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if feasible_u0(model, x, mid, n, theta) else (mid, hi)
    return hi


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="filter.horizon"):
        FilterConfig.from_dict({"horizon": 0})
    with pytest.raises(ValueError, match=r"constraints\[0\].signal"):
        FilterConfig.from_dict({"constraints": [{"name": "a", "signal": "state:Nope", "upper": 1}]})
    with pytest.raises(ValueError, match="exactly one of upper, lower"):
        FilterConfig.from_dict({"constraints": [{"name": "a", "signal": "q_glc"}]})
    with pytest.raises(ValueError, match="filter.solver"):
        FilterConfig.from_dict({"solver": "magic"})
    with pytest.raises(ValueError, match="unknown field"):
        FilterConfig.from_dict({"horizn": 3})
    cfg = FilterConfig.from_dict({"constraints": [
        {"name": "q", "signal": "q_glc", "upper": 1.67, "theta_index": 0},
        {"name": "g0", "signal": "p_g0", "lower": 35.0, "theta_index": 1}]})
    assert cfg.n_theta == 2


def test_one_step_prediction_matches_noise_free_plant(model, filt):
    for u0, u in ((0.857, 0.0), (0.857, 1.0), (0.4, 0.7)):
        sim = PerfusionSimulator(uncertainty=UncertaintyConfig().noise_free(), u_initial=u0, model=model)
        x = sim.x.copy()
        meas = sim.step(u)
        _, sig = filt._predict(x, [u] * filt.N)
        assert abs(float(sig[0, 1]) / meas.q_glc - 1) < 1e-4
        assert abs(float(sig[0, 0]) / model.q_glc(x) - 1) < 1e-12


def test_q_glc_decreases_in_every_input_of_the_plan(model, plant_states):
    """The claim behind the bisection: raising any u_i never raises a predicted q_glc."""
    grid = np.linspace(0, 1, 6)
    for x in plant_states[:6]:
        for i in range(3):
            qs = []
            for v in grid:
                plan = [0.6] * 3
                plan[i] = v
                qs.append(rollout_q(model, x, plan))
            assert np.all(np.diff(np.array(qs), axis=0) <= 1e-12)


def test_feasible_u_d_passes_unchanged(model, filt, plant_states):
    rng = np.random.default_rng(1)
    checked = 0
    for x in plant_states:
        for u_d, theta in zip(rng.uniform(0, 1, 4), rng.uniform(-0.05, 0.03, 4)):
            if not feasible_u0(model, x, u_d, filt.N, theta):
                continue
            r = filt.filter(x, u_d, theta)
            assert abs(r.u_applied - u_d) < 1e-6 and not r.modified and r.certified
            assert r.max_slack == 0.0 and r.fallback == "none"
            checked += 1
    assert checked >= 10


@pytest.mark.slow
def test_minimal_modification_matches_independent_bisection(model, filt, plant_states):
    rng = np.random.default_rng(2)
    modified = 0
    for x in plant_states:
        for u_d, theta in zip(rng.uniform(0, 1, 2), rng.uniform(-0.05, 0.03, 2)):
            if not feasible_u0(model, x, 1.0, filt.N, theta):
                continue                      # uncurable: covered by the slack test
            expect = closest_feasible_u0(model, x, u_d, filt.N, theta)
            r = filt.filter(x, u_d, theta)
            assert r.certified and r.fallback == "none", r.failure
            assert abs(r.u_applied - expect) < 1e-4, (u_d, r.u_applied, expect)
            assert r.max_slack <= 1e-7
            modified += r.modified
    assert modified >= 10


def test_uncurable_violation_uses_slack_and_recovers(model):
    """From the u = 0.3 steady state q_glc is far above 1.67: no plan reaches it in 3 samples."""
    x = model.steady_state(0.3)
    f = PredictiveFilter(model, FilterConfig(deadline_ms=1e6, **WIDE_THETA))
    assert model.q_glc(x) > 2.0
    for u_d in (0.0, 0.3, 0.9):
        r = f.filter(x, u_d, THETA)
        assert r.certified and r.fallback == "none"
        assert 0.0 <= r.u_applied <= 1.0 and all(0.0 <= u <= 1.0 for u in r.planned)
        # minimising slack first: the whole plan goes to u = 1, the side that lowers q_glc
        assert r.u_applied == pytest.approx(1.0, abs=1e-6) and r.modified
        q_ind = rollout_q(model, x, [1.0] * 3)
        assert r.max_slack == pytest.approx(q_ind.max() - (Q_REF - THETA), rel=1e-4)
        assert r.predicted["q_glc_max"] == pytest.approx(list(q_ind), rel=1e-4)
        assert r.g_now["q_glc_max"] > 0       # the current state already violates
        assert r.predicted["q_glc_max"][-1] < model.q_glc(x)


def test_partly_curable_violation_is_exact_penalty_optimum(model):
    """Steps 1..2 uncurable, step 3 curable: u_0 = 1 and the slack is exactly the unavoidable one."""
    x = model.steady_state(0.8)
    theta = Q_REF - rollout_q(model, x, [1.0] * 3)[1]        # step 2 just reachable with u = 1
    theta += 0.002                                           # ... now not: slack at steps 1 and 2
    f = PredictiveFilter(model, FilterConfig(deadline_ms=1e6, **WIDE_THETA))
    r = f.filter(x, 0.2, theta)
    q_ind = rollout_q(model, x, [1.0] * 3)
    assert r.u_applied == pytest.approx(1.0, abs=1e-6)
    assert sum(r.slack["q_glc_max"]) == pytest.approx(
        np.maximum(0, q_ind - (Q_REF - theta)).sum(), rel=1e-4)


def test_two_constraints_with_own_margins(model, plant_states):
    cfg = FilterConfig.from_dict({"deadline_ms": 1e6, "theta_max": 5.0, "constraints": [
        {"name": "q", "signal": "q_glc", "upper": Q_REF, "theta_index": 0},
        {"name": "g0", "signal": "p_g0", "lower": 35.0, "theta_index": 1}]})
    f = PredictiveFilter(model, cfg)
    x = plant_states[5]
    r = f.filter(x, 0.5, [0.0, 1.0])       # the P_G0 margin (1 point) is the binding one
    r_q = f.filter(x, 0.5, [0.0, 0.0])
    assert r.certified and r.u_applied >= r_q.u_applied
    assert min(r.predicted["g0"]) >= 36.0 - 1e-5 or r.max_slack > 0
    assert set(r.as_dict()["predicted"]) == {"q", "g0"}


def test_condensed_jacobian_matches_casadi_ad(model, filt):
    """The hand-written O(N) condensing (filter_kernels) against CasADi's AD of single shooting."""
    N, nc = 5, 1
    f = PredictiveFilter(model, FilterConfig(horizon=N, deadline_ms=1e6, **WIDE_THETA))
    step = model.rk4_function(1)
    x0, U, E = ca.SX.sym("x0", N_STATES), ca.SX.sym("U", N), ca.SX.sym("E", N)
    x, g = x0, []
    for i in range(N):
        x = step(x, U[i], ca.DM.ones(N_STATES), 5.0 / MINUTES_PER_DAY)
        g.append(model.rates_fn(x, ca.DM.ones(N_STATES))[0] - Q_REF + THETA - E[i])
    w = ca.vertcat(U, E)
    ref = ca.Function("ref", [w, x0], [ca.vertcat(*g), ca.jacobian(ca.vertcat(*g), w)])
    rng = np.random.default_rng(5)
    for xs in (model.steady_state(0.8), model.steady_state(0.3)):
        wv = np.r_[rng.uniform(0, 1, N), rng.uniform(0, 0.1, N * nc)]
        _, _, g_c, j_c = f._jac_fg(wv, np.r_[xs, 0.4, THETA])
        g_r, j_r = ref(wv, xs)
        assert np.allclose(np.array(g_c), np.array(g_r), rtol=1e-12, atol=1e-12)
        j_c, j_r = np.array(ca.densify(j_c)), np.array(ca.densify(j_r))
        assert np.max(np.abs(j_c - j_r)) <= 1e-9 * max(1.0, np.max(np.abs(j_r)))


@pytest.mark.parametrize("horizon", [3, 6])
@pytest.mark.slow
def test_condensed_answers_match_single_shooting(model, plant_states, horizon):
    """Default (condensed, compiled kernels) against the previous single-shooting solver with the
    kernels in the CasADi VM: same certification, same input, same slack."""
    new = PredictiveFilter(model, FilterConfig(horizon=horizon, deadline_ms=1e6, **WIDE_THETA))
    old = PredictiveFilter(model, FilterConfig(horizon=horizon, deadline_ms=1e6, **WIDE_THETA, shooting="single",
                                               compile_kernels=False))
    rng = np.random.default_rng(7)
    solved = 0
    for x in plant_states[::3] + [model.steady_state(0.8), model.steady_state(0.3)]:
        for u_d, theta in zip(rng.uniform(0, 1, 2), rng.uniform(-0.05, 0.03, 2)):
            a, b = new.filter(x, u_d, theta), old.filter(x, u_d, theta)
            assert (a.certified, a.fallback, a.solver_status) == (b.certified, b.fallback,
                                                                  b.solver_status), (a.failure, b.failure)
            assert abs(a.u_applied - b.u_applied) < 1e-7, (u_d, theta, a.u_applied, b.u_applied)
            if a.certified:
                assert a.max_slack == pytest.approx(b.max_slack, rel=1e-6, abs=1e-9)
                solved += a.iterations > 0
    assert solved >= 3


def test_building_a_filter_prints_no_solver_banner():
    """qpOASES writes its licence banner from C++ at construction; a node's console and log stay clean."""
    code = ("from perfusion_model.reactor import ReactorModel\n"
            "from safety_filter_node.filter_config import FilterConfig\n"
            "from safety_filter_node.predictive_filter import PredictiveFilter\n"
            "print('before', flush=True)\n"
            "PredictiveFilter(ReactorModel(), FilterConfig(solver='sqp_qpoases'))\n"
            "print('after', flush=True)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["before", "after"], out.stdout
    assert "qpOASES" not in out.stderr
