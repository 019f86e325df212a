"""Scenario events, one schedule for the in-process loop and the ROS supervisor.

An event sets a plant parameter once its trigger is met: at sample `at_sample`, or once the adaptor
has closed `after_windows` monitoring windows (the paper's "after the 10th monitoring count").
`due_events` is the one rule both runners apply before sample k is stepped, so an in-process run
and a lockstep run fire the same event at the same sample.
"""
from __future__ import annotations

from dataclasses import dataclass

from glyco_ros.param_table import Param, check

# the keys of one scenario.events entry: the one table of their types and ranges
EVENT_KEYS = {"parameter": Param("str", "disturbance_scale"), "value": Param("number", None, 0.0),
              "at_sample": Param("int", None, 0), "after_windows": Param("int", None, 0)}


@dataclass
class Event:
    """Set a plant parameter once a trigger is met: at sample `at_sample`, or after `after_windows`
    monitoring windows of the adaptor have closed (the paper's "after the 10th monitoring count")."""

    parameter: str
    value: float
    at_sample: int | None = None
    after_windows: int | None = None
    fired_at: int | None = None

    @classmethod
    def from_dict(cls, d: dict, where: str = "scenario.events") -> "Event":
        """Validated against EVENT_KEYS (the config check reads the same table)."""
        if d.get("parameter") != "disturbance_scale":
            raise ValueError(f"{where}.parameter: only 'disturbance_scale' is supported, "
                             f"got {d.get('parameter')!r}")
        value = check(EVENT_KEYS["value"], d.get("value"), f"{where}.value")
        triggers = [k for k in ("at_sample", "after_windows") if d.get(k) is not None]
        if len(triggers) != 1:
            raise ValueError(f"{where}: give exactly one of at_sample, after_windows")
        n = check(EVENT_KEYS[triggers[0]], d[triggers[0]], f"{where}.{triggers[0]}")
        return cls(parameter="disturbance_scale", value=float(value), **{triggers[0]: n})


def due_events(events: list[Event], k: int, windows: int) -> list[Event]:
    """The events not yet fired whose trigger holds before sample k; marked fired at k."""
    due = [ev for ev in events if ev.fired_at is None and (
        (ev.at_sample is not None and k >= ev.at_sample) or
        (ev.after_windows is not None and windows >= ev.after_windows))]
    for ev in due:
        ev.fired_at = k
    return due
