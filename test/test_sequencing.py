"""The sequencing rules of the graph, one test per rule, in plain Python (no processes).

glyco_ros.input_gate (what the plant applies), safety_filter_node.input_pairing (which
measurement the filter answers with which u_desired), margin_adaptor_node.sequencer (which cost goes
with which θ), glyco_ros.sample_index (which indices are believed).
"""
import math

import pytest
from hypothesis import given, settings, strategies as st

from margin_adaptor_node.sequencer import AdaptorSequencer
from glyco_ros import input_gate as gate_mod
from glyco_ros.input_gate import FallbackPolicy, PlantInputGate
from glyco_ros.sample_index import SampleIndexGuard
from safety_filter_node.input_pairing import InputPairing, PairingConfig


# ---------------------------------------------------------------------------------- plant gate
def test_gate_applies_the_filters_answer_to_the_current_sample_once():
    g = PlantInputGate()
    g.open(5)
    assert g.offer(5, 0.9, plan=[0.95, 1.0]) == "accepted"
    assert g.offer(5, 0.1) == "duplicate"
    a = g.decide()
    assert (a.sample, a.u, a.source, a.certified) == (5, 0.9, "certified", True)


@pytest.mark.parametrize("sample,u,trusted,verdict", [
    (4, 0.5, True, "late"), (6, 0.5, True, "ahead"), (5, 0.5, False, "foreign"),
    (5, math.nan, True, "invalid"), (5, 1.5, True, "invalid"), (5, -0.1, True, "invalid"),
    (math.inf, 0.5, True, "invalid"), (5.5, 0.5, True, "invalid"), (10**9, 0.5, True, "ahead")])
def test_gate_rejects_what_is_not_the_filters_answer_to_this_sample(sample, u, trusted, verdict):
    g = PlantInputGate()
    g.open(5)
    assert g.offer(sample, u, trusted=trusted) == verdict
    assert not g.has_input and g.counts[verdict] == 1
    assert g.decide().source != "certified"


def test_gate_rejects_inputs_when_not_waiting():
    g = PlantInputGate()
    assert g.offer(0, 0.5) == "not_waiting"
    g.open(0)
    g.decide()
    assert g.offer(0, 0.5) == "late" or g.offer(0, 0.5) == "not_waiting"


def test_plan_fallback_follows_the_last_certified_plan_then_goes_safe():
    g = PlantInputGate(FallbackPolicy("plan", safe_input=1.0))
    g.open(10)
    g.offer(10, 0.8, plan=[0.85, 0.9])       # certified inputs for samples 11 and 12
    g.decide()
    out = []
    for k in (11, 12, 13, 14):
        g.open(k)
        out.append((g.decide().u, g.fallback_run))
    assert out == [(0.85, 1), (0.9, 2), (1.0, 3), (1.0, 4)]
    g.open(15)
    g.offer(15, 0.7)
    assert g.decide().source == "certified" and g.fallback_run == 0


def test_hold_is_bounded_then_safe():
    g = PlantInputGate(FallbackPolicy("hold", hold_max_samples=2, safe_input=1.0))
    g.open(0)
    g.offer(0, 0.6)
    g.decide()
    srcs = []
    for k in range(1, 5):
        g.open(k)
        a = g.decide()
        srcs.append((a.source, a.u))
    assert srcs == [("hold", 0.6), ("hold", 0.6), ("safe", 1.0), ("safe", 1.0)]


@pytest.mark.parametrize("kwargs,field", [({"policy": "forever"}, "missed_step_policy"),
                                          ({"hold_max_samples": -1}, "hold_max_samples"),
                                          ({"safe_input": 2.0}, "safe_input")])
def test_fallback_policy_rejects_bad_settings_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        FallbackPolicy(**kwargs)


# one message in the property test: (sample offset from current, u, trusted)
message = st.tuples(st.integers(-3, 3) | st.just(10**9), st.floats(-1, 2) | st.just(math.nan),
                    st.booleans())


@settings(max_examples=300, deadline=None)
@given(st.lists(st.lists(message, max_size=6), min_size=1, max_size=30),
       st.sampled_from(gate_mod.POLICIES))
def test_any_interleaving_applies_only_the_filters_answers_or_the_documented_fallback(steps, policy):
    """Whatever arrives (late, ahead, duplicate, foreign, malformed), the plant applies at sample k
    either the first trusted valid answer for k, or the fallback: a certified plan element, a
    bounded hold or the safe input; always within [0, 1]."""
    g = PlantInputGate(FallbackPolicy(policy, hold_max_samples=2, safe_input=1.0))
    held = 0
    for k, msgs in enumerate(steps):
        g.open(k)
        first = next((u for d, u, t in msgs if t and d == 0 and 0 <= u <= 1), None)
        for d, u, t in msgs:
            g.offer(k + d, u, plan=[0.99] * 3, trusted=t)
        a = g.decide()
        assert 0.0 <= a.u <= 1.0
        if first is not None:
            assert (a.source, a.u) == ("certified", first)
            held = 0
        else:
            assert a.source in ("plan", "hold", "safe")
            if a.source == "plan":
                assert a.u == 0.99
            held += 1
            assert a.source != "hold" or held <= 2


# ---------------------------------------------------------------------------------- sample index
def test_a_single_far_ahead_index_is_not_believed_but_a_confirmed_one_is():
    g = SampleIndexGuard(max_ahead=12)
    assert g.judge(10**9, 5) == "ahead"
    assert g.judge(6, 5) == "accepted"          # the real plant goes on
    assert g.judge(500, 6) == "ahead" and g.judge(501, 6) == "accepted"   # a plant that moved on
    assert g.judge(3, 6) == "repeat" and g.judge(-1, 6) == "invalid"
    assert g.judge(10**9, -1) == "accepted"     # nothing held yet (a restarted node): follow


# ---------------------------------------------------------------------------------- filter pairing
def P(**kw):
    return InputPairing(PairingConfig(**kw))


def test_measurement_then_u_desired_is_computed_at_once():
    p = P()
    assert p.on_measurement(0, 0.0) == "accepted"
    assert p.due(0.0) is None
    p.on_u_desired(0.9, 0.001)
    d = p.due(0.001)
    assert (d.sample, d.u_d, d.stale) == (0, 0.9, False)


def test_an_early_u_desired_is_used_at_once_in_normal_operation():
    p = P(grace_s=0.02)
    p.on_u_desired(0.7, 0.0)                    # overtook its measurement
    p.on_measurement(0, 0.001)
    d = p.due(0.001)                            # no sample went without an answer: no wait
    assert (d.sample, d.u_d) == (0, 0.7)


def test_after_a_stale_sample_an_early_u_desired_waits_the_grace():
    p = P(grace_s=0.02, stale_timeout_s=1.0)
    p.on_measurement(0, 0.0)
    assert p.due(1.0).stale
    p.on_measurement(1, 1.001)
    p.on_u_desired(0.5, 1.002)
    p.due(1.002)
    p.on_u_desired(0.7, 1.003)                  # early for 2, but possibly a late answer
    p.on_measurement(2, 1.004)
    assert p.due(1.005) is None                 # a newer answer may still come
    d = p.due(1.03)
    assert (d.sample, d.u_d) == (2, 0.7)


def test_a_late_answer_is_replaced_by_the_real_one_within_the_grace():
    """The controller answered k-1 late: that answer is early for k, k's real answer follows."""
    p = P(grace_s=0.02)
    p.on_measurement(0, 0.0)
    p.on_u_desired(0.5, 0.0)
    p.due(0.0)
    p.on_u_desired(0.61, 0.005)                 # arrives before measurement 1: held as early
    p.on_measurement(1, 0.006)
    p.on_u_desired(0.62, 0.008)                 # the real answer to 1
    d = p.due(0.009)
    assert (d.sample, d.u_d) == (1, 0.62) and p.u_counts["late"] == 1


def test_stale_u_desired_gives_the_fallback_and_its_late_answer_is_dropped():
    p = P(stale_timeout_s=2.0, early_window_s=0.25)
    p.on_measurement(3, 10.0)
    assert p.due(11.9) is None
    d = p.due(12.0)
    assert d.sample == 3 and d.stale and math.isnan(d.u_d)
    p.on_u_desired(0.4, 12.5)                   # the answer to 3, too late: held, not yet judged
    p.on_measurement(4, 12.8)                   # 0.3 s later: it was no early answer to 4
    assert p.u_counts["late"] == 1 and p.due(12.8) is None
    p.on_u_desired(0.45, 12.81)
    assert p.due(12.81).u_d == 0.45


def test_after_a_stale_sample_an_answer_that_overtakes_its_measurement_is_not_dropped():
    """A respawned controller whose answer reaches the filter just before the measurement it
    answers (the take order of two readers is not the wire's): each such answer is the early
    answer to the next sample, not the late answer to the one that fell back. Dropping it as late
    left every later sample on the fallback (seen once in the fault matrix's kill_controller)."""
    p = P(stale_timeout_s=1.0, grace_s=0.02, early_window_s=0.25)
    t = 0.0
    p.on_measurement(0, t)
    assert p.due(t + 1.0).stale                 # the controller was killed: 0 falls back
    t += 1.0
    used = []
    for k in range(1, 6):
        t += 0.005                              # the plant steps on the fallback
        p.on_u_desired(0.5 + k / 100, t)        # its answer to k, taken just before ...
        p.on_measurement(k, t + 0.002)          # ... measurement k
        d = p.due(t + 0.002) or p.due(t + 0.002 + 0.02)
        assert d is not None and d.sample == k, (k, d)
        used.append(d.u_d)
        t += 0.03
    assert used == [0.5 + k / 100 for k in range(1, 6)] and p.u_counts["late"] == 0


def test_a_controller_late_twice_is_back_in_step_within_two_samples():
    """Replays the timing of a controller that sleeps 2x the stale timeout on samples 5 and 6."""
    p = P(stale_timeout_s=1.0, grace_s=0.02)
    t, pairs = 0.0, {}
    answers = []                     # (arrival time, value = the sample it answers)
    late = {5: 2.0, 6: 2.0}
    busy_until = 0.0
    for k in range(12):
        p.on_measurement(k, t)
        # the controller is single-threaded: it answers k after its previous answer
        start = max(t, busy_until)
        busy_until = start + late.get(k, 0.001)
        answers.append((busy_until, float(k)))
        while True:
            pending = sorted(a for a in answers if a[0] > t)
            nxt = min([a[0] for a in pending], default=math.inf)
            deadline = t + (p.next_deadline(t) or 0)
            if nxt <= deadline:
                t = nxt
                p.on_u_desired(pending[0][1], t)
                answers.remove(pending[0])
            else:
                t = deadline
            d = p.due(t)
            if d is not None:
                pairs[d.sample] = d.u_d
                t += 0.001                     # the plant steps, publishes the next measurement
                break
    # the late answers land on samples 6 and 8 (5 and 7 fall back: nothing in time); the last
    # late answer is used at sample 8, and from 2 samples later every sample has its own answer
    assert all(pairs[k] == k for k in range(0, 5)), pairs
    assert all(pairs[k] == k for k in range(10, 12)), pairs
    assert all(math.isnan(u) or k - 2 <= u <= k for k, u in pairs.items()), pairs


def test_wait_for_adaptor_then_stale_computes_with_the_u_desired():
    p = P(wait_for_adaptor=True, stale_timeout_s=1.0)
    p.on_measurement(2, 0.0)
    p.on_u_desired(0.8, 0.0)
    assert p.due(0.5) is None
    p.on_adaptor_status(10**6)                  # a status far ahead does not open the gate
    assert p.due(0.6) is None
    d = p.due(1.0)
    assert (d.u_d, d.stale) == (0.8, False) and "adaptor" in d.reason


def test_foreign_and_nan_inputs_do_not_pair():
    p = P()
    p.on_measurement(0, 0.0)
    assert p.on_u_desired(0.1, 0.0, trusted=False) == "foreign"
    assert p.on_u_desired("0.5", 0.0) == "invalid"
    assert p.on_measurement(1, 0.0, trusted=False) == "foreign"
    assert p.due(0.0) is None
    assert p.on_u_desired(math.nan, 0.01) == "accepted"     # a bad answer: the core falls back
    d = p.due(0.01)
    assert d.sample == 0 and math.isnan(d.u_d) and not d.stale


def test_a_newer_measurement_supersedes_one_still_waiting():
    p = P()
    p.on_measurement(0, 0.0)
    p.on_measurement(1, 1.0)
    p.on_u_desired(0.9, 1.0)
    assert p.due(1.0).sample == 1 and p.counts["superseded"] == 1


def test_realtime_uses_the_freshest_u_desired_or_falls_back():
    """Real time waits up to answer_deadline_s for an answer received after the measurement (issue
    #25: the real-time answer to k is the controller's answer to k), then uses the latest one while
    it is younger than the stale timeout (counted as stale), else the fallback."""
    p = P(lockstep=False, stale_timeout_s=1.0, answer_deadline_s=0.1)
    p.on_u_desired(0.6, 0.0)
    p.on_measurement(0, 0.5)
    assert p.due(0.5) is None                   # the answer to 0 may still come
    d = p.due(0.601)
    assert (d.u_d, d.early, d.stale) == (0.6, True, False) and p.stale_answers == 1
    p.on_measurement(1, 2.0)
    d = p.due(2.101)
    assert d.stale and math.isnan(d.u_d) and p.samples_without_answer == 1


# ---------------------------------------------------------------------------------- adaptor
def test_adaptor_waits_for_the_theta_of_the_previous_sample():
    s = AdaptorSequencer(status_timeout_s=1.0)
    s.on_measurement(0, "m0", 0.0)
    assert s.next(0.0).sample == 0
    s.on_measurement(1, "m1", 1.0)
    assert s.next(1.1) is None
    s.on_filter_status(0, 0.05, signal=0.34)
    d = s.next(1.2)
    assert (d.sample, d.theta_prev, d.reason, d.signal_prev) == (1, 0.05, "", 0.34)
    s.on_measurement(2, "m2", 2.0)
    s.on_filter_status(1, 0.05)                  # a filter without a mismatch estimate
    assert s.next(2.0).signal_prev is None


def test_adaptor_tells_unattributed_when_the_filter_status_never_comes():
    s = AdaptorSequencer(status_timeout_s=1.0)
    s.on_measurement(0, "m0", 0.0)
    s.next(0.0)
    s.on_measurement(1, "m1", 1.0)
    assert s.next(1.5) is None
    d = s.next(2.0)
    assert d.sample == 1 and d.theta_prev is None and s.counts["unattributed"] == 1
    s.on_measurement(2, "m2", 2.1)
    s.on_measurement(3, "m3", 2.2)               # the plant moved on: no waiting for 1's status
    assert s.next(2.2).sample == 2 and s.next(2.2) is None


def test_adaptor_resumes_after_its_persisted_sample_and_rejects_strays():
    s = AdaptorSequencer(resume_after=40)
    assert s.on_measurement(40, "old", 0.0) == "repeat"
    assert s.on_measurement(41, "m", 0.0) == "accepted"
    assert s.on_measurement(10**9, "x", 0.0) == "ahead"
    assert s.on_measurement(42, "x", 0.0, trusted=False) == "foreign"
    assert not s.on_filter_status(40, math.nan)
    assert s.on_filter_status(40, 0.01)
    assert s.next(0.0).sample == 41


# ------------------------------------------------------------------------------ scenario events
def test_scenario_events_fire_once_when_their_trigger_holds():
    from glyco_guard.params.scenario_events import Event, due_events
    at = Event("disturbance_scale", 0.7, at_sample=5)
    after = Event("disturbance_scale", 0.5, after_windows=2)
    events = [at, after]
    assert due_events(events, 4, windows=1) == []
    assert due_events(events, 5, windows=1) == [at] and at.fired_at == 5
    assert due_events(events, 6, windows=1) == []            # fired once
    assert due_events(events, 9, windows=2) == [after] and after.fired_at == 9
    assert due_events(events, 10, windows=5) == []


# ------------------------------------------------------------------ the adaptor's θ request
def test_theta_request_asks_when_not_in_force_and_backs_off_after_failures():
    from margin_adaptor_node.theta_request import ThetaRequest
    r = ThetaRequest(max_backoff=4)
    assert r.due(0, 0.01)                     # sample 0: always (the filter's start θ is unknown)
    r.start(0, 0.01, now=0.0)
    assert not r.due(0, 0.01) and not r.due(1, 0.02)      # one request at a time
    assert r.accepted().theta == 0.01 and r.in_force == 0.01
    assert not r.due(1, 0.01) and r.due(1, 0.02)          # in force: nothing to ask
    retries = []
    k = 1
    for _ in range(4):                        # rejected four times: retried after 1, 2, 4, 4 samples
        while not r.due(k, 0.02):
            k += 1
        retries.append(k)
        r.start(k, 0.02, now=float(k))
        assert r.failed().sample == k
    assert [b - a for a, b in zip(retries, retries[1:])] == [1, 2, 4]
    assert r.rejections == 4 and r.in_force == 0.01
    while not r.due(k, 0.02):
        k += 1
    r.start(k, 0.02, now=float(k))
    r.accepted()
    assert r.backoff == 1 and r.in_force == 0.02 and not r.due(k + 1, 0.02)


def test_theta_request_expires_by_the_timeout_given_at_each_check():
    from margin_adaptor_node.theta_request import ThetaRequest
    r = ThetaRequest()
    assert not r.expired(100.0, 1.0)          # nothing in flight
    r.start(3, 0.02, now=10.0)
    assert not r.expired(10.9, 1.0) and r.expired(11.1, 1.0)
    assert not r.expired(11.1, 5.0)           # set_timeout_s raised at run time: still waiting
    with pytest.raises(RuntimeError):
        r.start(4, 0.03, now=11.2)
