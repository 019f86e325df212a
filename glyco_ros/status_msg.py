"""Typed codecs of the per-sample status records: `safety_filter/status`, `margin_adaptor/status`.

On the wire they stay standard `diagnostic_msgs/DiagnosticStatus` with string key/values (so a bag
reads without our code: numbers as Python's `str`, booleans `True`/`False`, lists and dicts as
JSON). In code they are `FilterStatus` / `AdaptorStatus`: parsed once, in one place, with a
`StatusError` that says which key is missing or unreadable, instead of ad-hoc `== "True"` checks
in every reader.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from glyco_ros.message_auth import TAG_KEY


class StatusError(ValueError):
    """A status record without a usable required key."""


def encode(value) -> str:
    """One value as the string a status record carries (lists and dicts as JSON)."""
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(value)
    return str(value)


def to_msg(name: str, level: bytes, message: str, values: dict) -> DiagnosticStatus:
    return DiagnosticStatus(level=level, name=name, hardware_id=name, message=message,
                            values=[KeyValue(key=k, value=encode(v)) for k, v in values.items()])


def values_of(msg: DiagnosticStatus) -> dict[str, str]:
    """The record's key values, without its auth tag (glyco_ros.message_auth: not content)."""
    return {kv.key: kv.value for kv in msg.values if kv.key != TAG_KEY}


def number(text: str | None, default: float = math.nan) -> float:
    """A float from a record's string ('None', '' or unreadable: `default`); a JSON list: its first entry."""
    if text is None or text in ("", "None"):
        return default
    try:
        if text.startswith("["):
            first = json.loads(text)
            return float(first[0]) if first else default
        return float(text)
    except (ValueError, TypeError, IndexError):
        return default


def _numbers(text: str | None) -> tuple:
    """A JSON list of numbers as a tuple of floats (non-finite kept); () if absent or unreadable."""
    if not text:
        return ()
    try:
        values = json.loads(text)
        return tuple(float(v) for v in values) if isinstance(values, list) else ()
    except (ValueError, TypeError):
        return ()


def _required(values: dict, key: str, cast, what: str):
    try:
        value = cast(values[key])
    except KeyError:
        raise StatusError(f"{what} status without '{key}'") from None
    except (ValueError, TypeError):
        raise StatusError(f"{what} status with an unreadable '{key}': {values[key]!r}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise StatusError(f"{what} status with a non-finite '{key}': {values[key]!r}")
    return value


def _sample(text: str) -> int:
    k = int(text)
    if k < 0:
        raise ValueError(text)
    return k


@dataclass(frozen=True)
class FilterStatus:
    """The filter's answer to one sample (the audit record; `values` keeps every key as sent)."""

    sample: int
    u_d: float                  # NaN: the sample was computed without a u_desired (stale)
    u_applied: float            # NaN if the record has none (the supervisor requires it, the adaptor not)
    theta: float                # the first margin in force
    modified: bool
    certified: bool
    fallback: str
    values: dict = field(default_factory=dict, repr=False)

    @property
    def mismatch(self) -> tuple:
        """The m the filter predicted with (() if none or unreadable); parsed when read."""
        return _numbers(self.values.get("mismatch"))

    @classmethod
    def from_msg(cls, msg: DiagnosticStatus) -> FilterStatus:
        v = values_of(msg)
        return cls(sample=_required(v, "sample", _sample, "filter"),
                   u_d=number(v.get("u_d")),
                   u_applied=number(v.get("u_applied")),
                   theta=_required(v, "theta", number, "filter"),
                   modified=v.get("modified") == "True", certified=v.get("certified") == "True",
                   fallback=v.get("fallback", ""), values=v)


@dataclass(frozen=True)
class AdaptorStatus:
    """The adaptor's state after one sample."""

    sample: int
    phase: str = ""
    theta: float = math.nan     # the θ it requests
    windows: int = 0
    alarms: int = 0
    iterations: int = 0
    J_star: float = math.nan
    J_monitor: float = math.nan
    values: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_msg(cls, msg: DiagnosticStatus) -> AdaptorStatus:
        v = values_of(msg)
        count = lambda key: int(number(v.get(key), 0.0))  # noqa: E731
        try:
            windows, alarms, iterations = count("windows"), count("alarms"), count("iterations")
        except (ValueError, OverflowError):
            raise StatusError(f"adaptor status with unreadable counts: {v}") from None
        return cls(sample=_required(v, "sample", _sample, "adaptor"), phase=v.get("phase", ""),
                   theta=number(v.get("theta")), windows=windows, alarms=alarms, iterations=iterations,
                   J_star=number(v.get("J_star")), J_monitor=number(v.get("J_monitor")), values=v)
