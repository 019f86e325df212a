"""Scenario events, one schedule for the in-process loop and the ROS supervisor.

An event sets a plant parameter once its trigger is met: at sample `at_sample`, or once the adaptor
has closed `after_windows` monitoring windows (the paper's "after the 10th monitoring count").
`due_events` is the one rule both runners apply before sample k is stepped, so an in-process run
and a lockstep run fire the same event at the same sample.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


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
        if d.get("parameter") != "disturbance_scale":
            raise ValueError(f"{where}.parameter: only 'disturbance_scale' is supported, "
                             f"got {d.get('parameter')!r}")
        value = d.get("value")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or value < 0:
            raise ValueError(f"{where}.value: must be a finite number >= 0, got {value!r}")
        triggers = [k for k in ("at_sample", "after_windows") if d.get(k) is not None]
        if len(triggers) != 1:
            raise ValueError(f"{where}: give exactly one of at_sample, after_windows")
        n = d[triggers[0]]
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"{where}.{triggers[0]}: must be an integer >= 0, got {n!r}")
        return cls(parameter="disturbance_scale", value=float(value), **{triggers[0]: n})


def due_events(events: list[Event], k: int, windows: int) -> list[Event]:
    """The events not yet fired whose trigger holds before sample k; marked fired at k."""
    due = [ev for ev in events if ev.fired_at is None and (
        (ev.at_sample is not None and k >= ev.at_sample) or
        (ev.after_windows is not None and windows >= ev.after_windows))]
    for ev in due:
        ev.fired_at = k
    return due
