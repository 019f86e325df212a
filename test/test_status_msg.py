"""Status codecs: what the filter and the adaptor publish is read back typed, and a record without a
usable required key is refused by name (glyco_ros.status_msg)."""
import math

import pytest
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from glyco_ros.status_msg import AdaptorStatus, FilterStatus, StatusError, number, to_msg


def filter_values(**over):
    v = {"sample": 7, "u_d": 0.8, "u_applied": 0.86, "theta": 0.016, "modified": True,
         "certified": True, "fallback": "none", "planned": [0.86, 0.9], "slack": {"q_glc_max": [0.0]}}
    v.update(over)
    return v


def test_filter_status_round_trip_is_typed():
    st = FilterStatus.from_msg(to_msg("/perfusion/safety_filter", DiagnosticStatus.OK, "m", filter_values()))
    assert (st.sample, st.u_d, st.u_applied, st.theta) == (7, 0.8, 0.86, 0.016)
    assert st.modified is True and st.certified is True and st.fallback == "none"
    assert st.values["planned"] == "[0.86, 0.9]"          # lists travel as JSON


def test_booleans_false_and_a_stale_u_d_read_back():
    st = FilterStatus.from_msg(to_msg("f", DiagnosticStatus.WARN, "m",
                                      filter_values(modified=False, certified=False, u_d=math.nan)))
    assert st.modified is False and st.certified is False and math.isnan(st.u_d)


def test_several_margins_read_as_the_first():
    st = FilterStatus.from_msg(to_msg("f", DiagnosticStatus.OK, "m", filter_values(theta=[0.02, 1.0])))
    assert st.theta == 0.02


@pytest.mark.parametrize("key,value,message", [
    ("sample", None, "without 'sample'"), ("sample", "-3", "unreadable 'sample'"),
    ("sample", "x", "unreadable 'sample'"), ("theta", None, "without 'theta'"),
    ("theta", "None", "non-finite 'theta'")])
def test_a_filter_status_without_a_usable_key_is_refused_by_name(key, value, message):
    values = {k: str(v) for k, v in filter_values().items()}
    if value is None:
        del values[key]
    else:
        values[key] = value
    msg = DiagnosticStatus(values=[KeyValue(key=k, value=v) for k, v in values.items()])
    with pytest.raises(StatusError, match=message):
        FilterStatus.from_msg(msg)


def test_adaptor_status_counts_and_missing_numbers():
    st = AdaptorStatus.from_msg(to_msg("a", DiagnosticStatus.OK, "m", {
        "sample": 12, "phase": "monitoring", "theta": 0.01, "J_star": None, "J_monitor": 0.9,
        "windows": 3, "alarms": 1, "iterations": 4}))
    assert (st.sample, st.phase, st.windows, st.alarms, st.iterations) == (12, "monitoring", 3, 1, 4)
    assert math.isnan(st.J_star) and st.J_monitor == 0.9 and st.theta == 0.01
    with pytest.raises(StatusError, match="'sample'"):
        AdaptorStatus.from_msg(to_msg("a", DiagnosticStatus.OK, "m", {"phase": "learning"}))


def test_number_reads_what_records_carry():
    assert number("1.5") == 1.5 and number("[2.0, 3.0]") == 2.0
    assert math.isnan(number("None")) and math.isnan(number("")) and number(None, 0.0) == 0.0


def test_a_filter_status_without_u_applied_reads_as_nan():
    """The adaptor needs only sample and θ (the supervisor checks u_applied itself)."""
    msg = DiagnosticStatus(values=[KeyValue(key="sample", value="2"), KeyValue(key="theta", value="0.016")])
    st = FilterStatus.from_msg(msg)
    assert st.sample == 2 and st.theta == 0.016 and math.isnan(st.u_applied) and math.isnan(st.u_d)


def test_the_mismatch_the_filter_predicted_with_reads_as_numbers():
    st = FilterStatus.from_msg(to_msg("f", DiagnosticStatus.OK, "m", filter_values(mismatch=[1.2, 0.9, 1.0])))
    assert st.mismatch == (1.2, 0.9, 1.0)
    assert FilterStatus.from_msg(to_msg("f", DiagnosticStatus.OK, "m", filter_values())).mismatch == ()
    assert FilterStatus.from_msg(to_msg("f", DiagnosticStatus.OK, "m", filter_values(mismatch=[]))).mismatch == ()
    garbled = to_msg("f", DiagnosticStatus.OK, "m", filter_values())
    garbled.values.append(KeyValue(key="mismatch", value="[1.2, oops"))
    assert FilterStatus.from_msg(garbled).mismatch == ()
