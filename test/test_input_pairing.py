"""The filter's pairing of answers as controllers send them (issue #25 items 3-4): stamped exact
pairing, the settle window of a periodic controller, real time's wait for the answer to k, the
counts the run reports, and the decoding of the three u_desired types."""
from __future__ import annotations

import math
import random

import pytest
from builtin_interfaces.msg import Time
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from safety_filter_node import answer_msg
from safety_filter_node.answer_msg import AnswerError, decode
from safety_filter_node.input_pairing import InputPairing, PairingConfig


def P(**kw):
    return InputPairing(PairingConfig(**kw))


# ---------------------------------------------------------------------------------- stamped
def test_stamped_answers_pair_exactly_and_an_older_one_is_dropped_as_stale():
    p = P(stamped=True)
    p.on_measurement(0, 0.0)
    assert p.on_u_desired(0.4, 0.001, sample=0) == "accepted"
    d = p.due(0.001)
    assert (d.sample, d.u_d, d.early) == (0, 0.4, False)
    p.on_measurement(1, 0.01)
    # a periodic controller repeats its answer to 0 after measurement 1: dropped, never used, and
    # not stale (0 was decided on it)
    assert p.on_u_desired(0.4, 0.012, sample=0) == "repeat"
    assert p.due(0.013) is None
    p.on_u_desired(0.5, 0.02, sample=1)
    assert p.due(0.02).u_d == 0.5
    assert (p.stale_answers, p.answers, p.decisions, p.samples_without_answer) == (0, 3, 2, 0)
    assert p.answers_per_sample == 1.5
    p.on_measurement(2, 0.03)
    assert p.due(2.04).stale                      # the controller missed 2 ...
    assert p.on_u_desired(0.55, 2.1, sample=2) == "stale"     # ... its answer is too late
    assert p.on_u_desired(0.55, 2.1, sample=1) == "repeat"
    assert p.stale_answers == 1


def test_stamped_by_header_stamp_and_a_future_answer_is_held_for_its_sample():
    p = P(stamped=True)
    p.on_measurement(0, 0.0, stamp=0)
    p.on_u_desired(0.3, 0.001, stamp=0)
    assert p.due(0.001).u_d == 0.3
    assert p.on_u_desired(0.9, 0.002, stamp=600 * 10**9) == "accepted"    # for sample 2: held
    p.on_measurement(1, 0.003, stamp=300 * 10**9)
    assert p.due(0.004) is None                   # the held answer is not sample 1's
    p.on_u_desired(0.6, 0.005, stamp=300 * 10**9)
    assert p.due(0.005).u_d == 0.6
    p.on_measurement(2, 0.006, stamp=600 * 10**9)
    d = p.due(0.006)
    assert (d.sample, d.u_d, d.early) == (2, 0.9, True) and p.stale_answers == 0


def test_stamped_without_its_answer_falls_back_and_held_older_answers_count_stale():
    p = P(stamped=True, stale_timeout_s=1.0)
    p.on_u_desired(0.2, 0.0, sample=1)            # for 1, but the plant moves on to 3 (outage)
    p.on_u_desired(0.2, 0.0, sample=2)
    p.on_measurement(3, 0.1)
    assert p.stale_answers == 2
    p.on_u_desired(0.7, 0.2, sample=2)            # an old answer: not 3's
    assert p.due(1.0) is None
    d = p.due(1.1)
    assert d.stale and math.isnan(d.u_d) and p.samples_without_answer == 1
    assert p.stale_answers == 3


def test_stamped_rejects_a_sample_that_is_no_index():
    p = P(stamped=True)
    p.on_measurement(0, 0.0)
    assert p.on_u_desired(0.5, 0.0, sample=-1) == "invalid"
    assert p.on_u_desired(0.5, 0.0) == "invalid"          # neither sample nor stamp
    assert p.due(0.0) is None and p.u_counts["invalid"] == 2


# ---------------------------------------------------------------------------------- settle
def test_settle_window_uses_the_newest_answer_of_a_periodic_controller():
    p = P(answer_settle_s=0.04)
    p.on_measurement(0, 0.0)
    p.on_u_desired(0.85, 0.0)                     # (nothing before 0: both are its answers)
    p.due(0.04)
    p.on_u_desired(0.85, 0.05)                    # the timer repeats the answer to 0 ...
    p.on_measurement(1, 0.06)
    p.on_u_desired(0.85, 0.07)                    # ... and once more after measurement 1
    assert p.due(0.08) is None                    # still inside the settle window
    p.on_u_desired(0.61, 0.09)                    # the answer to 1
    d = p.due(0.10)
    assert (d.sample, d.u_d, d.early) == (1, 0.61, False)
    assert p.u_counts["late"] == 0                # repeats of a periodic controller are not "late"


def test_settle_window_with_only_an_early_answer_uses_it_and_counts_it_stale():
    p = P(answer_settle_s=0.04, stale_timeout_s=1.0)
    p.on_u_desired(0.7, 0.0)
    p.on_measurement(0, 0.01)
    assert p.due(0.03) is None
    d = p.due(0.05)
    assert (d.u_d, d.early) == (0.7, True) and p.stale_answers == 1


def test_settle_window_without_any_answer_waits_for_the_stale_timeout():
    p = P(answer_settle_s=0.04, stale_timeout_s=1.0)
    p.on_measurement(0, 0.0)
    assert p.due(0.5) is None and p.next_deadline(0.5) == pytest.approx(0.5)
    p.on_u_desired(0.3, 0.6)
    assert p.due(0.6).u_d == 0.3                  # the window is over: at once


def test_unstamped_early_answer_without_settle_is_used_at_once_and_counted():
    """The stale answer the run can observe: a controller one sample behind answers before the
    measurement it is used for."""
    p = P()
    for k in range(5):
        p.on_u_desired(0.5, k * 0.1)              # its answer to k-1, sent before measurement k
        p.on_measurement(k, k * 0.1 + 0.01)
        assert p.due(k * 0.1 + 0.01).early
    assert (p.stale_answers, p.decisions) == (5, 5)


def test_an_event_driven_controller_is_never_stale_whatever_the_delivery_order():
    """A controller answers k after measurement k was published; its answer may reach the filter
    first (a controller reading `measurement` itself, the filter's delivery late on a loaded host,
    seen over DDS). Judged by when each was published, every sample has its own answer, none stale."""
    rng = random.Random(3)
    p = P()
    t, used = 0.0, []
    for k in range(200):
        t_meas_sent, t_ans_sent = t, t + rng.uniform(0.0005, 0.005)
        if rng.random() < 0.5:                    # the answer overtakes its measurement
            p.on_u_desired(k / 1000, t_ans_sent + 0.001, sent=t_ans_sent)
            p.on_measurement(k, t_ans_sent + 0.002, sent=t_meas_sent)
        else:
            p.on_measurement(k, t_meas_sent + 0.001, sent=t_meas_sent)
            p.on_u_desired(k / 1000, t_ans_sent + 0.001, sent=t_ans_sent)
        d = p.due(t_ans_sent + 0.003)
        used.append(d.u_d)
        assert not d.early
        t = t_ans_sent + 0.004
    assert used == [k / 1000 for k in range(200)]
    assert (p.stale_answers, p.samples_without_answer) == (0, 0)


def test_an_answer_taken_after_its_measurement_is_not_early_whatever_the_other_hosts_clock():
    p = P()
    p.on_measurement(0, 1.0, sent=1.0)
    p.on_u_desired(0.5, 1.01, sent=0.95)          # the controller's host clock is 60 ms behind
    d = p.due(1.01)
    assert not d.early and p.stale_answers == 0


def test_realtime_takes_an_answer_that_overtook_its_measurement_at_once():
    p = P(lockstep=False, answer_deadline_s=0.1)
    p.on_u_desired(0.5, 0.0)
    p.on_measurement(0, 0.001)
    p.due(0.5)
    p.on_u_desired(0.6, 1.002, sent=1.001)        # received first, published after measurement 1
    p.on_measurement(1, 1.003, sent=1.0)
    d = p.due(1.003)
    assert (d.sample, d.u_d, d.early) == (1, 0.6, False)


# ---------------------------------------------------------------------------------- real time
def test_realtime_waits_for_the_answer_to_k_not_the_one_to_k_minus_1():
    p = P(lockstep=False, stale_timeout_s=2.0, answer_deadline_s=0.075)
    p.on_measurement(0, 0.0)
    assert p.due(0.5) is None                     # the very first answer: up to the stale timeout
    p.on_u_desired(0.8, 0.6)
    d = p.due(0.6)
    assert (d.sample, d.u_d, d.stale, d.early) == (0, 0.8, False, False)
    p.on_measurement(1, 1.0)                      # the answer to 0 is older: wait for 1's
    assert p.due(1.0) is None and p.next_deadline(1.0) == pytest.approx(0.075)
    p.on_u_desired(0.75, 1.004)
    assert p.due(1.004).u_d == 0.75
    p.on_measurement(2, 1.3)                      # no answer to 2 in time: the latest, counted stale
    d = p.due(1.3 + 0.076)
    assert (d.u_d, d.early) == (0.75, True) and p.stale_answers == 1


def test_realtime_first_sample_without_any_answer_falls_back_at_the_stale_timeout():
    p = P(lockstep=False, stale_timeout_s=1.0, answer_deadline_s=0.05)
    p.on_measurement(0, 0.0)
    assert p.due(0.9) is None
    d = p.due(1.0)
    assert d.stale and "within 1.0 s" in d.reason
    p.on_measurement(1, 1.2)                      # from then on: the deadline
    assert p.due(1.2 + 0.051).stale


def test_realtime_with_settle_uses_the_newest_answer_after_the_window():
    p = P(lockstep=False, answer_settle_s=0.04, answer_deadline_s=0.1)
    p.on_u_desired(0.5, 0.0)
    p.on_measurement(0, 0.01)
    p.on_u_desired(0.5, 0.02)                     # a periodic controller's repeat
    assert p.due(0.03) is None
    p.on_u_desired(0.66, 0.04)
    d = p.due(0.05)
    assert (d.u_d, d.early) == (0.66, False)


def test_realtime_stamped_waits_for_its_own_answer_or_falls_back():
    p = P(lockstep=False, stamped=True, stale_timeout_s=1.0, answer_deadline_s=0.05)
    p.on_measurement(0, 0.0)
    p.on_u_desired(0.4, 0.01, sample=0)
    assert p.due(0.01).u_d == 0.4
    p.on_measurement(1, 0.3)
    p.on_u_desired(0.4, 0.31, sample=0)           # a repeat of the answer to 0: not 1's
    assert p.due(0.34) is None
    d = p.due(0.351)
    assert d.stale and "no answer to sample 1" in d.reason and p.stale_answers == 0
    assert p.on_u_desired(0.4, 0.4, sample=1) == "stale"


# ---------------------------------------------------------------------------------- decoding
def _js(names=(), positions=(), sec=0, nanosec=0):
    m = JointState(name=list(names), position=[float(v) for v in positions])
    m.header.stamp = Time(sec=sec, nanosec=nanosec)
    return m


def test_decode_each_type():
    assert decode(Float64(data=0.3), answer_msg.FLOAT64).u == 0.3
    assert decode(Float64MultiArray(data=[0.7]), answer_msg.MULTIARRAY).u == 0.7
    a = decode(_js(positions=[0.2], sec=300), answer_msg.JOINT_STATE)
    assert (a.u, a.stamp_ns, a.sample) == (0.2, 300 * 10**9, None)
    a = decode(_js(["sample", "u_desired"], [7, 0.45]), answer_msg.JOINT_STATE)
    assert (a.u, a.sample) == (0.45, 7) and a.stamped
    a = decode(_js(["u_desired", "p_g0"], [0.5, 35.0], sec=5, nanosec=1), answer_msg.JOINT_STATE)
    assert (a.u, a.stamp_ns) == (0.5, 5 * 10**9 + 1)


@pytest.mark.parametrize("msg, msg_type, field", [
    (Float64MultiArray(data=[]), answer_msg.MULTIARRAY, "got 0"),
    (Float64MultiArray(data=[0.5, 0.5]), answer_msg.MULTIARRAY, "got 2"),
    (_js(), answer_msg.JOINT_STATE, "position: empty"),
    (_js(["u_desired", "sample"], [0.5]), answer_msg.JOINT_STATE, "2 name(s) but 1"),
    (_js(["u", "sample"], [0.5, 1]), answer_msg.JOINT_STATE, "no 'u_desired'"),
    (_js(["u_desired", "sample"], [0.5, 1.5]), answer_msg.JOINT_STATE, "'sample'"),
    (_js(["u_desired", "sample"], [0.5, math.nan]), answer_msg.JOINT_STATE, "'sample'"),
])
def test_decode_rejects_malformed_answers_naming_the_field(msg, msg_type, field):
    with pytest.raises(AnswerError, match="JointState|Float64MultiArray") as exc:
        decode(msg, msg_type)
    assert field in str(exc.value)


def test_a_nan_answer_is_decoded_and_the_pairing_hands_it_to_the_core_for_its_fallback():
    a = decode(Float64MultiArray(data=[math.nan]), answer_msg.MULTIARRAY)
    p = P()
    p.on_measurement(0, 0.0)
    assert p.on_u_desired(a.u, 0.001) == "accepted"
    d = p.due(0.001)
    assert math.isnan(d.u_d) and not d.stale      # the filter core answers NaN with its fallback


def test_type_names_short_and_full():
    assert answer_msg.full_type("JointState") == answer_msg.JOINT_STATE
    assert answer_msg.full_type("std_msgs/msg/Float64") == answer_msg.FLOAT64
    assert answer_msg.is_stamped("JointState") and not answer_msg.is_stamped("Float64MultiArray")
    with pytest.raises(ValueError, match="u_desired_type: must be one of"):
        answer_msg.full_type("Float32")


def test_the_run_says_what_it_saw_of_the_controller_with_the_remedy():
    from glyco_guard.run.summary import controller_warnings
    ok = {"node": "/perfusion/controller", "type": "std_msgs/msg/Float64", "answer_settle_s": 0.0,
          "answers": 61, "answers_per_sample": 1.0, "stale_answers": 0, "samples_without_answer": 0}
    assert controller_warnings(ok) == []
    stale = controller_warnings(dict(ok, stale_answers=3))
    assert len(stale) == 1 and "3 sample(s) decided on an answer sent before" in stale[0]
    assert "stamp your answers (--controller-type JointState)" in stale[0]
    # a timer, unstamped, no settle window: which answer is k's cannot be seen, so it is said
    timer = controller_warnings(dict(ok, answers_per_sample=14.8))
    assert len(timer) == 1 and "14.8 unstamped answers per sample" in timer[0]
    assert controller_warnings(dict(ok, answers_per_sample=14.8, answer_settle_s=0.05)) == []
    stamped = dict(ok, type="sensor_msgs/msg/JointState", answers_per_sample=15.0)
    assert controller_warnings(stamped) == []      # repeats of a stamped answer are harmless
    assert "came after the filter had decided" in controller_warnings(dict(stamped, stale_answers=1))[0]


def test_the_next_deadline_never_spins_on_a_window_already_past():
    """The node arms a one-shot timer at next_deadline: past a settle window that is waiting for
    something else (the adaptor, a fresh answer), it must point at the stale deadline, not at 0."""
    p = P(answer_settle_s=0.04, wait_for_adaptor=True, stale_timeout_s=1.0)
    p.on_measurement(0, 0.0)
    p.on_u_desired(0.5, 0.01)
    assert p.next_deadline(0.01) == pytest.approx(0.03)
    assert p.due(0.05) is None                                 # no adaptor status yet
    assert p.next_deadline(0.05) == pytest.approx(0.95)
    r = P(lockstep=False, answer_settle_s=0.04, answer_deadline_s=0.2)
    r.on_u_desired(0.5, 0.0)
    r.on_measurement(0, 0.01)
    r.due(0.5)
    r.on_measurement(1, 1.0)                                  # no fresh answer: the deadline
    assert r.next_deadline(1.0) == pytest.approx(0.2)
    r.on_u_desired(0.6, 1.01)
    assert r.next_deadline(1.01) == pytest.approx(0.03)
