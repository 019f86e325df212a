"""Build `diagnostic_msgs/DiagnosticArray` messages the same way in every node (no rclpy import).

There is no diagnostic_updater wheel, so nodes publish arrays themselves. The one trap this helper
exists for: `DiagnosticStatus.level` is a `byte` field, and a Python int there serialises to garbage
(2 -> b'\\x96'); the level is therefore taken by name and mapped to the bytes constants.
"""
from __future__ import annotations

from typing import Mapping

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

LEVELS = {"OK": DiagnosticStatus.OK, "WARN": DiagnosticStatus.WARN,
          "ERROR": DiagnosticStatus.ERROR, "STALE": DiagnosticStatus.STALE}


def status(name: str, level: str, message: str, hardware_id: str,
           values: Mapping[str, object] | None = None) -> DiagnosticStatus:
    """One status; `level` is 'OK', 'WARN', 'ERROR' or 'STALE'; values are stringified."""
    try:
        level_byte = LEVELS[level]
    except KeyError:
        raise ValueError(f"level must be one of {sorted(LEVELS)}, got {level!r}") from None
    return DiagnosticStatus(level=level_byte, name=name, message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=str(k), value=str(v))
                                    for k, v in (values or {}).items()])


def array(statuses: list[DiagnosticStatus], stamp=None) -> DiagnosticArray:
    """Wrap statuses; pass `stamp` (builtin_interfaces/Time, e.g. `node.get_clock().now().to_msg()`)."""
    msg = DiagnosticArray(status=statuses)
    if stamp is not None:
        msg.header.stamp = stamp
    return msg


def level_name(level: bytes) -> str:
    """Inverse of the mapping, for readers and tests: b'\\x02' -> 'ERROR'."""
    return {v: k for k, v in LEVELS.items()}[bytes(level)]


def build(name: str, level: str, message: str, hardware_id: str,
          values: Mapping[str, object] | None = None, stamp=None) -> DiagnosticArray:
    """The common case: an array holding one status."""
    return array([status(name, level, message, hardware_id, values)], stamp)


class SampleStamp:
    """The header stamp of a node's diagnostics. Lockstep (`plant_time`): the plant time of the
    latest sample the node handled (its measurement's header.stamp; 0 before the first), so no
    node needs /clock for it (each /clock message woke every node on sim time, several per
    sample). Real time: `clock_now()`, the node's own clock."""

    def __init__(self, clock_now, plant_time: bool) -> None:
        self._clock_now, self.plant_time = clock_now, plant_time
        self._stamp = Time()

    def note(self, stamp) -> None:
        """A sample handled: `stamp` is its measurement's header.stamp (plant time)."""
        if self.plant_time:
            self._stamp = stamp

    def __call__(self):
        return self._stamp if self.plant_time else self._clock_now()


class RecentWarnings:
    """WARN for `window_s` (steady clock) after the last warning event, not forever after one:
    the cumulative counts stay in the key values, the level says what is true now."""

    def __init__(self, window_s: float = 60.0) -> None:
        import time
        self._clock = time.monotonic
        self.window_s = window_s
        self._last = float("-inf")

    def note(self) -> None:
        self._last = self._clock()

    def level(self, error: bool = False) -> str:
        if error:
            return "ERROR"
        return "WARN" if self._clock() - self._last <= self.window_s else "OK"


def age_s(t_last: float | None) -> str:
    """Seconds since a steady-clock time, for the 'data age' key values ('-' if never)."""
    import time
    return "-" if t_last is None else f"{time.monotonic() - t_last:.3f}"
