"""Value quality and time: is an OPC UA reading fit to become part of the filter's measurement?

Plain Python (the client turns asyncua's DataValue into a `Reading`). One bad entry makes the whole
sample invalid: the filter must not use a measurement assembled from a mix of fresh and stale or
good and bad values. Every rejection is counted by reason and named (entry, reason, detail), so an
invalid sample is never silently passed on and never silently dropped.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime, timezone

from plant_gateway.tag_map import Tag

NUMERIC_TYPES = ("Double", "Float", "Int16", "Int32", "Int64", "UInt16", "UInt32", "UInt64", "Byte",
                 "SByte")
BAD_STATUS = "bad_status"        # StatusCode not Good (Bad or Uncertain)
NO_TIMESTAMP = "no_timestamp"    # no SourceTimestamp: its age cannot be known
STALE = "stale"                  # SourceTimestamp older than the entry's max_age_s
FUTURE = "future"                # SourceTimestamp ahead of the gateway's clock beyond the tolerance
WRONG_TYPE = "wrong_type"        # not a numeric scalar
NON_FINITE = "non_finite"
OUT_OF_RANGE = "out_of_range"
MISSING = "missing"              # the read returned nothing for the node
REASONS = (BAD_STATUS, NO_TIMESTAMP, STALE, FUTURE, WRONG_TYPE, NON_FINITE, OUT_OF_RANGE, MISSING)


@dataclass(frozen=True)
class Reading:
    """What the server returned for one node."""

    value: object
    variant_type: str          # asyncua VariantType name, e.g. "Double"
    status_good: bool
    status_name: str           # e.g. "Good", "BadSensorFailure", "UncertainLastUsableValue"
    source_timestamp: datetime | None


@dataclass(frozen=True)
class Rejection:
    entry: str
    reason: str
    detail: str

    def __str__(self) -> str:
        return f"{self.entry}: {self.reason} ({self.detail})"


def judge(tag: Tag, r: Reading | None, now: datetime, future_tolerance_s: float
          ) -> tuple[float | None, Rejection | None]:
    """(value in the graph's unit, None) or (None, the rejection)."""
    def no(reason, detail):
        return None, Rejection(tag.entry, reason, detail)
    if r is None:
        return no(MISSING, f"nothing read from {tag.node}")
    if not r.status_good:
        return no(BAD_STATUS, r.status_name)
    if r.source_timestamp is None:
        return no(NO_TIMESTAMP, f"{tag.node} has no SourceTimestamp")
    ts = r.source_timestamp if r.source_timestamp.tzinfo else r.source_timestamp.replace(tzinfo=timezone.utc)
    age = (now - ts).total_seconds()
    if age > tag.max_age_s:
        return no(STALE, f"{age:.3f} s old, max_age_s {tag.max_age_s:g}")
    if -age > future_tolerance_s:
        return no(FUTURE, f"{-age:.3f} s ahead of the gateway's clock, tolerance {future_tolerance_s:g} s")
    if r.variant_type not in NUMERIC_TYPES or isinstance(r.value, bool) or \
            not isinstance(r.value, (int, float)):
        return no(WRONG_TYPE, f"{r.variant_type} {type(r.value).__name__}, a numeric scalar wanted")
    if not math.isfinite(r.value):
        return no(NON_FINITE, repr(r.value))
    v = tag.convert(float(r.value))
    if not tag.low <= v <= tag.high:
        return no(OUT_OF_RANGE, f"{v!r} {tag.unit} outside [{tag.low:g}, {tag.high:g}]")
    return v, None


@dataclass
class SampleCheck:
    """Judges whole samples and keeps the counts the node reports."""

    tags: tuple
    future_tolerance_s: float = 2.0
    counts: dict = field(default_factory=lambda: {r: 0 for r in REASONS})
    invalid_samples: int = 0
    last: str = ""

    def judge(self, k: int, readings: dict, now: datetime | None = None
              ) -> tuple[dict, list[Rejection]]:
        """({entry: value} of the good entries, the rejections: the sample is valid if there are none)."""
        now = now or datetime.now(timezone.utc)
        values, rejections = {}, []
        for tag in self.tags:
            v, why = judge(tag, readings.get(tag.entry), now, self.future_tolerance_s)
            if why is None:
                values[tag.entry] = v
            else:
                rejections.append(why)
                self.counts[why.reason] += 1
        if rejections:
            self.invalid_samples += 1
            self.last = f"sample {k} invalid: " + "; ".join(map(str, rejections[:3])) + \
                (f"; +{len(rejections) - 3} more" if len(rejections) > 3 else "")
        return values, rejections
