"""Behaviour of the constraint adaptor (FDSA + cost monitor) on the synthetic cost, its persistence and
its input checks."""
import dataclasses
import json

import numpy as np
import pytest

from margin_adaptor_node.adaptor import Adaptor, AdaptorConfig, StateFileError
from margin_adaptor_node.fdsa import FdsaConfig, FdsaLearner, gains
from margin_adaptor_node.monitor import MonitorConfig
from margin_adaptor_node.synthetic import SyntheticCost, detector_trials
from margin_adaptor_node.violation_cost import CostConfig, violation_cost

COST = SyntheticCost()


def drive(adaptor, cost, rng, n=None, until=None):
    """Ideal filter: the requested θ is in force from the next sample; returns the requests made."""
    requests = []
    k = 0
    while (n is None or k < n) and not (until and until(adaptor)):
        theta = adaptor.theta_request
        request = adaptor.tell(float(cost.sample(theta, rng)), theta)
        requests.append(request)
        k += 1
        assert k < 50_000
    return requests


def learn(seed, config=None):
    adaptor = Adaptor(config or AdaptorConfig())
    drive(adaptor, COST, np.random.default_rng(seed), until=lambda a: a.phase != "learning")
    return adaptor


# ---------------------------------------------------------------- FDSA convergence (paper gains)

def test_paper_gains_converge_near_optimum_within_15_iterations_for_9_of_10_seeds():
    good = 0
    for seed in range(10):
        a = learn(seed)
        its = a.history["iterations"]
        good += len(its) <= 15 and its[-1]["converged"] and abs(a.status()["theta_star"] - COST.theta_opt) <= 0.01
    assert good >= 9


def test_first_iteration_projects_minus_point_and_uses_actual_width():
    a = Adaptor()
    assert a.theta_request == pytest.approx(0.016)          # θ_0 + c_1
    while a.theta_request != 0.0:                           # θ_0 − c_1 = −0.016 projected onto θ_min = 0
        a.tell(1.0, a.theta_request)
    assert a.history["iterations"] == []
    for _ in range(48):
        a.tell(2.0, 0.0)
    it = a.history["iterations"][0]
    assert it["points"] == [[0.016], [0.0]]
    assert it["DJ"][0] == pytest.approx((1.0 - 2.0) / 0.016)  # width 0.016, not 2·c_1
    a_1, _ = gains(1, a.config.fdsa)
    assert it["theta_next"][0] == pytest.approx(a_1 / 0.016)  # descent: θ − a·DJ moves up, away from the high cost


def _first_pair(cfg, j_plus, j_minus):
    learner = FdsaLearner(cfg, 0.0)
    learner.tell_mean(j_plus)
    return learner, learner.tell_mean(j_minus)


def test_paper_projection_declares_convergence_at_the_bound_when_the_first_difference_is_positive():
    """The trap of issue #14: from θ0 = θ_min the pair is (c_1, 0); J(c_1) > J(0) gives a step cut to 0."""
    learner, rec = _first_pair(FdsaConfig(), 1.2, 1.0)
    assert rec["cut_by_projection"] and rec["step"] == 0.0
    assert learner.converged and learner.theta[0] == 0.0


def test_cut_not_small_never_converges_from_a_step_the_projection_cut():
    learner, rec = _first_pair(FdsaConfig(boundary="cut_not_small"), 1.2, 1.0)
    assert rec["cut_by_projection"] and not learner.converged and learner.theta[0] == 0.0
    # a genuinely small unprojected step at the bound still counts
    learner, rec = _first_pair(FdsaConfig(boundary="cut_not_small"), 1.0 + 1e-3, 1.0)
    assert learner.converged


def test_reflect_mirrors_the_step_at_the_bound_and_leaves_it():
    cfg = FdsaConfig(boundary="reflect")
    learner, rec = _first_pair(cfg, 1.2, 1.0)
    a_1, c_1 = gains(1, cfg)
    raw = -a_1 * (1.2 - 1.0) / c_1
    assert learner.theta[0] == pytest.approx(-raw) and learner.theta[0] > cfg.rho_learning
    assert not learner.converged
    hi = FdsaLearner(dataclasses.replace(cfg, theta_max=0.015), 0.0)
    hi.tell_mean(0.0)
    hi.tell_mean(1.0)                                   # raw step a_1/0.015 ≈ 0.023 > θ_max = 0.015
    assert hi.theta[0] == pytest.approx(0.03 - a_1 / 0.015) and 0.0 < hi.theta[0] < 0.015


def test_interior_start_makes_the_first_pair_symmetric_inside_the_bounds():
    cfg = FdsaConfig(interior_start=True)
    learner = FdsaLearner(cfg, 0.0)
    _, c_1 = gains(1, cfg)
    assert learner.theta[0] == pytest.approx(c_1)
    assert [p[0] for p in learner.points] == pytest.approx([2 * c_1, 0.0])
    assert FdsaLearner(cfg, 0.1).theta[0] == pytest.approx(0.1)   # an interior start is kept
    a = Adaptor(AdaptorConfig.from_dict({"fdsa": {"interior_start": True, "boundary": "reflect"}}))
    assert a.theta_request == pytest.approx(2 * c_1)


def test_consecutive_needs_that_many_small_steps_in_a_row():
    cfg = FdsaConfig(consecutive=3, boundary="reflect")
    learner = FdsaLearner(cfg, 0.05)
    n = 0
    while not learner.done:
        learner.tell_mean(1.0)                          # flat: every step is 0
        n += 1
    assert learner.converged and learner.j == 3 and n == 6


@pytest.mark.parametrize("data, message", [({"fdsa": {"boundary": "bounce"}}, "fdsa.boundary"),
                                           ({"fdsa": {"interior_start": 1}}, "fdsa.interior_start")])
def test_boundary_options_are_validated(data, message):
    with pytest.raises(ValueError, match=message):
        AdaptorConfig.from_dict(data)


def test_theta_stays_in_bounds_and_steps_descend():
    cfg = FdsaConfig(a=1.0, theta_max=0.05)
    learner = FdsaLearner(cfg, 0.04)
    for _ in range(20):
        if learner.done:
            break
        for p in list(learner.points):
            assert 0.0 <= p[0] <= 0.05
            learner.tell_mean(-p[0])                         # cost falls with θ: the optimum is θ_max
    assert learner.theta[0] == pytest.approx(0.05)


def test_vector_fdsa_uses_one_pair_per_component_and_spsa_one_pair():
    fd = FdsaLearner(FdsaConfig(theta0=(0.05, 0.05)), (0.05, 0.05))
    sp = FdsaLearner(FdsaConfig(theta0=(0.05, 0.05), gradient="spsa"), (0.05, 0.05))
    assert len(fd.points) == 4 and len(sp.points) == 2
    c_1 = gains(1, fd.cfg)[1]
    assert np.allclose(fd.points[0] - fd.points[1], [2 * c_1, 0]) and np.allclose(fd.points[2] - fd.points[3], [0, 2 * c_1])
    assert np.allclose(np.abs(sp.points[0] - sp.points[1]), 2 * c_1)


@pytest.mark.parametrize("gradient", ["fdsa", "spsa"])
def test_vector_margin_descends_a_2d_quadratic(gradient):
    cfg = FdsaConfig(a=1.0, theta0=(0.0, 0.1), gradient=gradient, max_iterations=200, rho_learning=1e-5)
    learner = FdsaLearner(cfg, cfg.theta0)
    target = np.array([0.03, 0.06])
    while not learner.done:
        learner.tell_mean(float(np.sum((learner.current_point - target) ** 2)))
    assert np.allclose(learner.theta, target, atol=0.01)


# ------------------------------------------------------------------------------------- monitor

def test_paper_monitor_no_alarm_on_stationary_stream_then_detects_30pct_drop_within_2_windows():
    a = learn(0)
    rng = np.random.default_rng(0)
    drive(a, COST, rng, until=lambda a: a.counts["windows"] >= 10)
    assert a.counts["alarms"] == 0 and a.phase == "monitoring"
    drive(a, COST.shifted(0.7, COST.theta_opt), rng,
          until=lambda a: a.counts["alarms"] or a.counts["windows"] >= 12)
    assert a.counts["alarms"] == 1 and a.history["windows"][-1]["triggered"]
    assert a.phase == "learning"


def test_relearning_restarts_gains_at_j1_from_theta_star():
    a = learn(0)
    theta_star = a.status()["theta_star"]
    rng = np.random.default_rng(1)
    drive(a, COST.shifted(0.5, COST.theta_opt), rng, until=lambda a: a.phase == "learning")
    s = a.status()
    assert s["j"] == 1 and s["counts"]["episodes"] == 2
    assert s["theta_requested"] == pytest.approx(theta_star + gains(1, a.config.fdsa)[1])


def test_welch_has_fewer_false_alarms_than_band_and_both_detect_a_30pct_drop():
    res = {d: detector_trials(COST, COST.theta_opt, MonitorConfig(detector=d), np.random.default_rng(5),
                              n_trials=60) for d in ("band", "welch")}
    assert res["welch"]["false_alarms"] < res["band"]["false_alarms"]
    assert res["welch"]["false_alarms_per_100_windows"] < 3.0
    assert all(r["detected_within_2"] == 1.0 for r in res.values())


# ---------------------------------------------------------------------------------- persistence

def _stream(n, seed):
    return np.random.default_rng(seed).gamma(14.6, 1 / 14.6, size=n)


def _run(adaptor, noise, theta_in_force):
    """Feed a fixed noise stream; cost depends on the θ in force (the filter applies requests at once)."""
    requests = []
    for z in noise:
        r = adaptor.tell(COST.mean(theta_in_force[0]) * float(z), theta_in_force[0])
        if r is not None:
            theta_in_force[0] = r
        requests.append(r)
    return requests


@pytest.mark.parametrize("config", [
    AdaptorConfig(),
    AdaptorConfig.from_dict({"settle_samples": 2, "fdsa": {"n_eval": 6}, "monitor": {"n_monitor": 6, "detector": "welch"}}),
    AdaptorConfig.from_dict({"fdsa": {"n_eval": 5, "theta0": [0.0, 0.02], "gradient": "spsa"}, "monitor": {"n_monitor": 5}}),
], ids=["paper", "short-windows-welch-settle", "vector-spsa"])
def test_resume_mid_window_makes_identical_decisions(tmp_path, config):
    noise = _stream(500, 3)
    straight = Adaptor(config)
    theta = [straight.theta_request]
    reference = _run(straight, noise, theta)

    path = tmp_path / "state.json"
    first = Adaptor(config, path)
    theta_r = [first.theta_request]
    part1 = _run(first, noise[:250], theta_r)
    del first
    resumed = Adaptor.load(path)
    part2 = _run(resumed, noise[250:], theta_r)

    assert part1 + part2 == reference
    assert sum(r is not None for r in reference) >= 3
    assert resumed.status() == straight.status()
    assert resumed.history == json.loads(json.dumps(straight.history))


def test_state_file_is_tagged_and_samples_are_journalled(tmp_path):
    path = tmp_path / "state.json"
    a = Adaptor(AdaptorConfig(), path)
    a.tell(0.5, a.theta_request)
    payload = json.loads(path.read_text())
    assert payload["format"] == "glyco_guard.margin_adaptor.state" and payload["version"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json", "state.json.journal"]
    assert Adaptor(AdaptorConfig(), path).window == [0.5]          # snapshot + journal replay


def test_window_close_writes_a_snapshot_and_a_torn_journal_line_is_the_in_flight_sample(tmp_path):
    path = tmp_path / "state.json"
    cfg = AdaptorConfig.from_dict({"fdsa": {"n_eval": 4}})
    a = Adaptor(cfg, path)
    for cost in (1.0, 2.0, 3.0, 4.0, 5.0):
        a.tell(cost, a.theta_request)
    snap = json.loads(path.read_text())["state"]
    assert snap["counts"]["samples"] == 4 and snap["window"] == []   # written when the window closed
    with open(a.journal_path, "a") as fh:                            # killed in the middle of a line
        fh.write('{"n": 6, "cost": 6.')
    b = Adaptor(cfg, path)
    assert b.counts["samples"] == 5 and b.window == [5.0] and b.theta_request == a.theta_request


def test_journal_without_state_file_is_not_silently_dropped(tmp_path):
    path = tmp_path / "state.json"
    (tmp_path / "state.json.journal").write_text('{"n": 1, "cost": 1.0, "theta": [0.016]}\n')
    with pytest.raises(StateFileError, match="exists without its state file"):
        Adaptor(AdaptorConfig(), path)


@pytest.mark.parametrize("content, match", [
    ("{not json", "cannot be read as JSON"),
    (json.dumps({"some": "other tool"}), "not a margin adaptor state file"),
    (json.dumps({"format": "glyco_guard.margin_adaptor.state", "version": 99}), "version 99"),
    (json.dumps({"format": "glyco_guard.margin_adaptor.state", "version": 1,
                 "config": AdaptorConfig().to_dict(), "state": {"phase": "learning"}}), "invalid state"),
])
def test_corrupt_or_foreign_state_file_fails_naming_file_and_is_not_overwritten(tmp_path, content, match):
    path = tmp_path / "state.json"
    path.write_text(content)
    with pytest.raises(StateFileError, match=match) as err:
        Adaptor(AdaptorConfig(), path)
    assert str(path) in str(err.value)
    assert path.read_text() == content


def test_state_file_from_another_config_is_refused(tmp_path):
    path = tmp_path / "state.json"
    Adaptor(AdaptorConfig(), path)
    before = path.read_text()
    with pytest.raises(StateFileError, match="different configuration"):
        Adaptor(AdaptorConfig.from_dict({"monitor": {"rho_monitor": 0.2}}), path)
    assert path.read_text() == before


# ------------------------------------------------------------------------------------ bad input

@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), None, "0.5"])
def test_non_finite_cost_is_rejected_counted_and_never_averaged(bad):
    a = Adaptor()
    theta = a.theta_request
    for _ in range(47):
        a.tell(1.0, theta)
    assert a.tell(bad, theta) is None
    assert a.counts["rejected_cost"] == 1 and a.status()["window_fill"] == 47
    a.tell(1.0, theta)
    assert a.status()["window_fill"] == 0
    assert a.learner.values == [1.0]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), None, [0.1, 0.2]])
def test_bad_theta_is_rejected_and_counted(bad):
    a = Adaptor()
    assert a.tell(1.0, bad) is None
    assert a.counts["rejected_theta"] == 1 and a.counts["accepted"] == 0


def test_samples_under_another_theta_and_settle_samples_are_not_counted():
    a = Adaptor(AdaptorConfig(settle_samples=3))
    theta = a.theta_request
    a.tell(1.0, 0.05)                       # the filter has not applied the request yet
    for _ in range(3):
        a.tell(9.0, theta)                  # settling
    a.tell(1.0, theta)
    assert a.counts["mismatched_theta"] == 1 and a.counts["settle_discarded"] == 3
    assert a.window == [1.0]


# ---------------------------------------------------------------------------------------- config

@pytest.mark.parametrize("data, message", [
    ({"fdsa": {"a": -1}}, "margin_adaptor.fdsa.a: must be > 0, got -1"),
    ({"fdsa": {"n_eval": 4.5}}, "margin_adaptor.fdsa.n_eval: must be a finite integer"),
    ({"fdsa": {"theta_min": 0.1, "theta_max": 0.05, "theta0": 0.1}}, "margin_adaptor.fdsa.theta_max"),
    ({"fdsa": {"theta0": 0.5}}, "margin_adaptor.fdsa.theta0: must lie in"),
    ({"fdsa": {"gradient": "adam"}}, "margin_adaptor.fdsa.gradient"),
    ({"monitor": {"rho_monitor": 1.5}}, "margin_adaptor.monitor.rho_monitor: must be < 1"),
    ({"monitor": {"detector": "sprt"}}, "margin_adaptor.monitor.detector"),
    ({"cost": {"penalty": "abs"}}, "margin_adaptor.cost.penalty"),
    ({"cost": {"lam": True}}, "margin_adaptor.cost.lam"),
    ({"fdsa": {"typo": 1}}, "margin_adaptor.fdsa.typo: unknown key"),
    ({"settle_samples": -1}, "margin_adaptor.settle_samples: must be >= 0"),
])
def test_invalid_config_field_is_named(data, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace(".", r"\.")):
        AdaptorConfig.from_dict(data)


def test_config_round_trips_through_plain_dict():
    cfg = AdaptorConfig.from_dict({"fdsa": {"theta0": [0.0, 0.01], "theta_max": [0.1, 0.2]},
                                   "monitor": {"detector": "welch"}, "settle_samples": 2})
    assert AdaptorConfig.from_dict(cfg.to_dict()) == cfg
    assert AdaptorConfig.from_dict({}) == AdaptorConfig()


# -------------------------------------------------------------------------------- violation cost

def test_violation_cost_penalty_readings():
    q = [1.57, 1.77]
    p = [38.0, 31.0]
    assert violation_cost(q, p).tolist() == pytest.approx([3.0, 10 * 0.1 + 4.0])
    assert violation_cost(q, p, CostConfig(penalty="one_sided_above")).tolist() == pytest.approx([3.0, 1.0])
    assert violation_cost(q, p, CostConfig(penalty="printed")).tolist() == pytest.approx([0.0, 5.0])
    assert isinstance(violation_cost(1.6, 35.0), float)


def test_status_is_compact_and_json_serialisable():
    a = learn(2)
    s = a.status()
    assert set(s) >= {"phase", "j", "theta_requested", "theta_star", "J_plus", "J_minus", "J_star",
                      "J_monitor", "counts"}
    assert s["phase"] == "baseline" and s["j"] is None and s["J_plus"] is not None
    json.dumps(s)


# ------------------------------------------------------------------- persisted values validated

def _state_with(tmp_path, edit):
    """A real state file (a few samples told), edited as `edit(payload['state'])` says."""
    path = tmp_path / "state.json"
    a = Adaptor(AdaptorConfig.from_dict({"fdsa": {"n_eval": 2}}), path)
    for cost in (1.0, 2.0, 3.0):
        a.tell(cost, a.theta_request)
    payload = json.loads(path.read_text())
    edit(payload["state"])
    path.write_text(json.dumps(payload))           # json writes NaN as the bare token NaN
    a.journal_path.unlink()
    return path, AdaptorConfig.from_dict({"fdsa": {"n_eval": 2}})


@pytest.mark.parametrize("edit, field", [
    (lambda s: s["request"].__setitem__(0, float("nan")), "state.request[0] = nan"),
    (lambda s: s["learner"].__setitem__("theta", [float("nan")]), "state.learner.theta[0] = nan"),
    (lambda s: s["window"].append(float("inf")), "state.window[0] = inf"),
    (lambda s: s["request"].__setitem__(0, 0.9), "field state.request"),          # beyond theta_max
    (lambda s: s["learner"].__setitem__("theta", [-0.1]), "field state.learner.theta"),
    (lambda s: s.__setitem__("settle_left", -3), "field state.settle_left"),
    (lambda s: s["counts"].__setitem__("samples", "many"), "field state.counts.samples"),
    (lambda s: s.__setitem__("last_sample", 1.5), "field state.last_sample"),
])
def test_a_bad_persisted_value_is_refused_naming_file_and_field(tmp_path, edit, field):
    path, cfg = _state_with(tmp_path, edit)
    before = path.read_text()
    with pytest.raises(StateFileError) as err:
        Adaptor(cfg, path)
    assert str(path) in str(err.value) and field in str(err.value), str(err.value)
    assert path.read_text() == before                                  # left untouched


def test_a_state_that_cannot_be_serialised_is_an_oserror_and_leaves_the_file(tmp_path):
    """The write path: a non-finite value in memory (however it got there) is a StateWriteError
    (an OSError: the node counts and reports it as it does a full disk), not a ValueError that
    would crash the node and, respawned from the same file, crash it again."""
    from margin_adaptor_node.adaptor_state import StateWriteError
    path = tmp_path / "state.json"
    cfg = AdaptorConfig.from_dict({"fdsa": {"n_eval": 2}})
    a = Adaptor(cfg, path)
    before = path.read_text()
    a.J_monitor = float("nan")
    a.tell(1.0, a.theta_request)
    with pytest.raises(OSError) as err:
        a.tell(2.0, a.theta_request)        # closes the window: the snapshot is written
    assert isinstance(err.value, StateWriteError) and "state.J_monitor" in str(err.value)
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


@pytest.mark.parametrize("line, field", [('{"n": 4, "cost": 1.0, "theta": [0.016], "k": "x"}', "field k"),
                                         ('{"n": 4, "cost": "1", "theta": [0.016], "k": 3}', "field cost"),
                                         ('{"n": 4, "cost": 1.0, "theta": "0.016", "k": 3}', "field theta")])
def test_a_bad_journal_line_is_refused_naming_line_and_field(tmp_path, line, field):
    path = tmp_path / "state.json"
    cfg = AdaptorConfig.from_dict({"fdsa": {"n_eval": 2}})
    a = Adaptor(cfg, path)
    for cost in (1.0, 2.0, 3.0):
        a.tell(cost, a.theta_request, sample=cost)
    with open(a.journal_path, "a") as fh:
        fh.write(line + "\n")
    with pytest.raises(StateFileError, match=rf"journal {a.journal_path} line 3 is corrupt.*{field}"):
        Adaptor(cfg, path)
