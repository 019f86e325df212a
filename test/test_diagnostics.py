"""glyco_ros.diagnostics: levels survive serialisation as the real bytes constants."""
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.serialization import deserialize_message, serialize_message

from glyco_ros import diagnostics


@pytest.mark.parametrize("level", ["OK", "WARN", "ERROR", "STALE"])
def test_round_trip_keeps_level_and_values(level):
    msg = diagnostics.build("node: task", level, "text", "hw-1", {"count": 3, "theta": 0.1})
    back = deserialize_message(serialize_message(msg), DiagnosticArray)
    status = back.status[0]
    assert status.level == getattr(DiagnosticStatus, level)
    assert diagnostics.level_name(status.level) == level
    assert (status.name, status.message, status.hardware_id) == ("node: task", "text", "hw-1")
    assert [(kv.key, kv.value) for kv in status.values] == [("count", "3"), ("theta", "0.1")]


def test_error_serialises_as_byte_two():
    raw = serialize_message(diagnostics.status("n", "ERROR", "", ""))
    assert raw[4] == 2  # after the CDR header: the level byte, not the int trap's 0x96


def test_unknown_level_is_rejected():
    with pytest.raises(ValueError):
        diagnostics.status("n", "FATAL", "", "")


def test_recent_warnings_level_follows_the_window():
    from glyco_ros.diagnostics import RecentWarnings
    now = [100.0]
    health = RecentWarnings(window_s=60.0)
    health._clock = lambda: now[0]
    assert health.level() == "OK"
    health.note()
    now[0] += 59.0
    assert health.level() == "WARN"
    now[0] += 2.0
    assert health.level() == "OK"                      # not WARN forever after one event
    assert health.level(error=True) == "ERROR"


def test_sample_stamp_is_the_plant_time_of_the_last_sample_in_lockstep():
    """Lockstep: the stamp says which sample the diagnostics describe (no /clock needed): 0 before
    the first measurement, then that measurement's header.stamp; real time: the node's clock."""
    from builtin_interfaces.msg import Time
    wall = Time(sec=1_797_000_000, nanosec=5)
    lock = diagnostics.SampleStamp(lambda: wall, plant_time=True)
    assert (lock().sec, lock().nanosec) == (0, 0)
    lock.note(Time(sec=600))
    back = deserialize_message(serialize_message(diagnostics.build("n: t", "OK", "", "", stamp=lock())),
                               DiagnosticArray)
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (600, 0)
    real = diagnostics.SampleStamp(lambda: wall, plant_time=False)
    real.note(Time(sec=600))
    assert real() == wall
