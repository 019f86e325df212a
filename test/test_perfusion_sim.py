"""The plant: real Hagrot data, ILRO regression, the paper's operating point, accuracy, bad input."""
import math
import shutil

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from glyco_guard.params.config import ConfigFileError, load_config, load_params_file
from perfusion_model.glycosylation import glycosylation_map
from perfusion_model.model_data import (DATA_DIR, METABOLITES, ModelDataError, load_model_data,
                                      load_validation_set)
from perfusion_model.reactor import (N_STATES, STATE_GLC, STATE_NAMES, ConfigError, ReactorConfig,
                                   ReactorModel)
from perfusion_sim.simulator import PerfusionSimulator, UncertaintyConfig


def test_loader_shapes_and_names():
    data = load_model_data()
    assert data.amac.shape == (23, 132)
    assert data.ka.shape == data.ki.shape == (132, 23)
    assert np.all(np.isfinite(data.amac)) and np.all(data.wmax > 0)
    assert data.base_medium["Glc"] == 60.0


def test_ilro_regression_289_steady_states():
    """Each of the 289 MATLAB steady states is a root of our balances to 1e-6 (the Newton step from
    it is at most 1e-6: our root is that close), and on every 12th medium the steady-state solver,
    started from the feed, lands on the MATLAB state."""
    medium, c_ss, _ = load_validation_set()
    model = ReactorModel(ReactorConfig(xv=21.730262, guard_eps=0.0))
    cols = [METABOLITES.index(m) for m in STATE_NAMES]
    x, c_in = ca.SX.sym("x", N_STATES), ca.SX.sym("c_in", N_STATES)
    xdot = model.balance_fn(x, c_in, ca.DM.ones(N_STATES))
    newton_step = ca.Function("step", [x, c_in], [-ca.solve(ca.jacobian(xdot, x), xdot)])
    steps = [np.max(np.abs(np.array(newton_step(c_ss[i, cols], medium[i, cols])).ravel()[:21]))
             for i in range(medium.shape[0])]
    assert medium.shape[0] == 289
    assert max(steps) <= 1e-6, (int(np.argmax(steps)), max(steps))
    worst = 0.0
    for i in range(0, medium.shape[0], 12):
        x_ss = model.steady_state(1.0, feed=medium[i, cols])
        worst = max(worst, np.max(np.abs(x_ss[:21] - c_ss[i, :21])))
    assert worst <= 1e-6, worst


def test_numpy_and_casadi_kinetics_agree(model):
    _, c_ss, q_ss = load_validation_set()
    kin = ReactorModel(ReactorConfig(guard_eps=0.0)).kinetics
    c = c_ss[5]
    q_np = kin.specific_rates(c)
    cs = ca.SX.sym("c", 23)
    q_ca = np.array(ca.Function("q", [cs], [kin.specific_rates(cs)])(c)).ravel()
    np.testing.assert_allclose(q_np, q_ca, rtol=1e-12, atol=1e-15)
    # and the stored MATLAB rates at the stored state (guard off)
    np.testing.assert_allclose(q_np[:21], q_ss[5, :21], rtol=1e-9, atol=1e-12)


def test_operating_point(model):
    x = model.steady_state(0.857)
    q = model.q_glc(x)
    assert abs(q - 1.67) / 1.67 < 0.01
    assert abs(glycosylation_map(None)(q) - 35.0) <= 0.2


def test_steady_states_nonnegative_and_q_decreasing(model):
    us = np.linspace(0.0, 1.0, 21)
    qs = []
    x = None
    for u in us:
        x = model.steady_state(u, x0=x)
        assert np.all(x >= 0), (u, x.min())
        qs.append(model.q_glc(x))
    assert np.all(np.diff(qs) < 0)


def test_mass_balance_closes_with_independent_rates(model):
    """Feed in = out + consumed, with rates from the NumPy path (not the CasADi one that solved it)."""
    cfg = model.config
    for u in (0.0, 0.5, 0.857, 1.0):
        x = model.steady_state(u)
        c23 = np.concatenate([x[:21], [0.0, 0.0]])
        q = model.kinetics.specific_rates(c23)
        q_states = np.concatenate([q[:21], [q[22]]])
        residual = cfg.flow / cfg.volume * (model.feed_vector(u) - x) + cfg.xv * q_states
        assert np.max(np.abs(residual)) < 1e-8
        glucose_in = cfg.flow * model.glucose_feed(u)
        assert glucose_in == pytest.approx(cfg.flow * x[STATE_GLC] - cfg.xv * q[17] * cfg.volume,
                                           rel=1e-10)


def test_integration_accuracy_against_bdf(model):
    sim = PerfusionSimulator(uncertainty=UncertaintyConfig().noise_free(), u_initial=1.0, model=model)
    x0 = sim.x.copy()
    q_sim = [sim.step(0.857).q_glc for _ in range(288)]
    ones = np.ones(N_STATES)
    xs = ca.SX.sym("x", N_STATES)
    jac = ca.Function("J", [xs], [ca.jacobian(model.rhs_fn(xs, 0.857, ones), xs)])
    sol = solve_ivp(lambda t, x: np.array(model.rhs_fn(x, 0.857, ones)).ravel(), (0, 1.0), x0,
                    method="BDF", rtol=1e-8, atol=1e-10, t_eval=np.arange(1, 289) * 5 / 1440,
                    jac=lambda t, x: np.array(jac(x)))
    q_ref = np.array([model.q_glc(sol.y[:, i]) for i in range(288)])
    assert np.max(np.abs(np.array(q_sim) - q_ref) / q_ref) < 1e-4


def test_same_seed_same_trajectory_bit_for_bit(model):
    def run(seed):
        sim = PerfusionSimulator(seed=seed, u_initial=0.857, model=model)
        return np.array([[m.q_glc, m.p_g0, m.delay_min] for m in (sim.step(0.85) for _ in range(50))])

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_sample_step_in_one_call_equals_the_steps_one_by_one(model):
    """The plant advances a sample with one mapaccum call over its RK4 steps (delay split, noise
    holds): the same states bit for bit as calling the step once per piece."""
    sim = PerfusionSimulator(uncertainty=UncertaintyConfig(slow_noise=0.7), seed=5, u_initial=0.857,
                             model=model, max_step_min=0.25)
    rng = np.random.default_rng(0)
    x = sim.x.copy()
    for _ in range(5):
        us, dts = list(rng.uniform(0, 1, 11)), list(rng.uniform(0, 0.6, 11) / 1440.0)
        ms = [1.0 + 0.3 * rng.uniform(-1, 1, N_STATES) for _ in range(11)]
        one_by_one = x
        for u, m, dt in zip(us, ms, dts):
            one_by_one = sim._rk4(one_by_one, u, m, dt)
        x_next = sim._chain(x, us, ms, dts)
        assert np.array_equal(x_next, np.array(one_by_one).ravel())
        x = x_next


def test_noise_realisation_independent_of_input(model):
    """Feedback-only and filtered runs must see the same uncertainty: draws do not depend on u."""
    s1 = PerfusionSimulator(seed=3, u_initial=0.857, model=model)
    s2 = PerfusionSimulator(seed=3, u_initial=0.857, model=model)
    d1 = [s1.step(0.8).delay_min for _ in range(20)]
    d2 = [s2.step(1.0 if k % 2 else 0.0).delay_min for k in range(20)]
    assert d1 == d2


def test_disturbance_scale_shrinks_noise(model):
    def spread(scale):
        sim = PerfusionSimulator(seed=1, u_initial=0.857, model=model,
                                 uncertainty=UncertaintyConfig(disturbance_scale=scale))
        return np.std([sim.step(0.857).q_glc for _ in range(200)])

    assert spread(0.7) < 0.8 * spread(1.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -0.1, 1.2, "0.5", None])
def test_step_rejects_bad_input(model, bad):
    sim = PerfusionSimulator(seed=0, u_initial=0.857, model=model)
    x_before = sim.x.copy()
    with pytest.raises(ValueError, match="u"):
        sim.step(bad)
    assert np.array_equal(sim.x, x_before) and sim.k == 0


def _copy_data(tmp_path):
    d = tmp_path / "data"
    shutil.copytree(DATA_DIR, d)
    return d


def test_corrupted_cell_is_named(tmp_path):
    d = _copy_data(tmp_path)
    path = d / "theta_132x47_raw.csv"
    lines = path.read_text().splitlines()
    cells = lines[5].split(",")
    cells[3] = "abc"
    lines[5] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ModelDataError, match=r"theta_132x47_raw.csv: row 6, column 'ki_Ile'"):
        load_model_data(d)


def test_truncated_file_is_named(tmp_path):
    d = _copy_data(tmp_path)
    path = d / "Amac_23x132.csv"
    path.write_text("\n".join(path.read_text().splitlines()[:10]) + "\n")
    with pytest.raises(ModelDataError, match=r"Amac_23x132.csv: expected 23 data rows, found 9"):
        load_model_data(d)


def test_negative_constant_is_named(tmp_path):
    d = _copy_data(tmp_path)
    path = d / "theta_132x47_raw.csv"
    text = path.read_text().replace("w2,1.11,", "w2,-1.11,")
    path.write_text(text)
    with pytest.raises(ModelDataError, match=r"row 3, column 'wmax_raw': must be >= 0"):
        load_model_data(d)


def test_medium_yaml_negative_and_missing(tmp_path):
    params = load_config()["perfusion_sim"]["reactor"]
    bad = dict(params, medium=dict(params["medium"], Gln=-1.0))
    with pytest.raises(ConfigError, match=r"reactor.medium.Gln: must be >= 0"):
        ReactorConfig.from_dict(bad)
    medium = dict(params["medium"])
    del medium["Asp"]
    with pytest.raises(ConfigError, match=r"reactor.medium.Asp: missing concentration"):
        ReactorConfig.from_dict(dict(params, medium=medium))
    with pytest.raises(ConfigError, match=r"uncertainty.state_noise: must be >= 0"):
        UncertaintyConfig.from_dict({"state_noise": -0.1})


def test_params_file_errors_name_the_file(tmp_path):
    f = tmp_path / "broken.yaml"
    f.write_text("perfusion_sim:\n  ros__parameters: [1, 2\n")
    with pytest.raises(ConfigFileError, match="broken.yaml: not valid YAML"):
        load_params_file(f)
    f.write_text("plant:\n  ros__parameters: {}\n")
    with pytest.raises(ConfigFileError, match="broken.yaml: unknown node 'plant'"):
        load_params_file(f)


def test_base_config_builds_the_plant():
    cfg = load_config()["perfusion_sim"]
    rc = ReactorConfig.from_dict(cfg["reactor"])
    uc = UncertaintyConfig.from_dict(cfg["uncertainty"])
    assert rc == ReactorConfig() and uc == UncertaintyConfig()


@pytest.mark.parametrize("uncertainty", [
    UncertaintyConfig(),                                                   # the paper's
    UncertaintyConfig(slow_noise=0.4, slow_noise_hold_min=7.3, input_uncertainty=0.1),  # off-grid slow
])
def test_a_restored_plant_continues_exactly_as_the_uninterrupted_one(model, uncertainty):
    """Resume (glyco-guard run --resume): the plant restarted from a recorded sample, its generator
    replayed, gives bit for bit the uninterrupted trajectory, with a disturbance_scale change
    before and one after the resume point."""
    def scale(j):                 # the scale step j -> j+1 is taken with
        return 1.0 if j < 7 else (0.7 if j < 19 else 0.4)
    inputs = [0.857 + 0.1 * math.sin(0.7 * k) for k in range(30)]
    straight = PerfusionSimulator(uncertainty=uncertainty, seed=3, u_initial=0.857, model=model)
    ms = [straight.measure()]
    for k, u in enumerate(inputs):
        straight.set_disturbance_scale(scale(k))
        ms.append(straight.step(u))
    resume_at = 12
    rec = ms[resume_at]
    plant = PerfusionSimulator(uncertainty=uncertainty, seed=3, u_initial=0.857, model=model)
    again = plant.restore(resume_at, rec.x, rec.u_applied, scale)
    assert (again.k, again.t_min, again.p_g0, again.q_glc) == (rec.k, rec.t_min, rec.p_g0, rec.q_glc)
    assert plant.disturbance_scale == scale(resume_at - 1)
    for k in range(resume_at, len(inputs)):
        plant.set_disturbance_scale(scale(k))
        m = plant.step(inputs[k])
        assert np.array_equal(m.x, ms[k + 1].x) and m.p_g0 == ms[k + 1].p_g0, k


def test_restore_refuses_a_bad_record(model):
    plant = PerfusionSimulator(seed=3, model=model)
    with pytest.raises(ValueError, match="x must be 22 finite"):
        plant.restore(5, [float("nan")] * 22, 0.8)
    with pytest.raises(ValueError, match="u_prev"):
        plant.restore(5, plant.x, 1.5)
    with pytest.raises(ValueError, match="sample must be an integer"):
        plant.restore(-1, plant.x, 0.8)
    plant.step(0.8)
    with pytest.raises(ValueError, match="only a fresh plant"):
        plant.restore(5, plant.x, 0.8)
