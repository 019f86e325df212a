"""The adaptor's sequencer: which sample's cost it tells next, attributed to which θ (plain Python).

Cost L_k (from measurement k) belongs to the θ the filter reports having used for u_{k-1}. The
sequencer hands out samples in index order once both are known. It never waits for ever:

- the filter's status for k-1 missing for `status_timeout_s` (filter dead or restarting, a sample
  the filter never answered), or a newer measurement already in (the plant has moved on): sample k
  is handed out with θ unknown — the node tells the cost as unattributed (not counted in any mean);
- after a restart it resumes after the last sample its persisted state holds (`resume_after`), so
  no sample's cost is told twice;
- measurements are taken only from the plant's publisher (`trusted`) and with believable indices
  (`SampleIndexGuard`); the filter's statuses only from the filter's publisher.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from glyco_ros.sample_index import ACCEPTED, SampleIndexGuard

FOREIGN = "foreign"


@dataclass(frozen=True)
class Due:
    sample: int
    payload: object
    theta_prev: float | None     # θ the filter used for sample-1 (None: unknown, cost unattributed)
    reason: str
    signal_prev: float | None = None   # the same filter answer's mismatch estimate (monitor signal)


class AdaptorSequencer:
    def __init__(self, status_timeout_s: float = 1.0, resume_after: int = -1, max_ahead: int = 12):
        self.status_timeout_s = float(status_timeout_s)
        self.done = int(resume_after)
        self.measurements: dict[int, tuple[object, float]] = {}   # sample -> (payload, arrival)
        self.used: dict[int, tuple[float, float | None]] = {}   # sample -> (θ, mismatch signal)
        self._index = SampleIndexGuard(max_ahead)
        self.counts = {"accepted": 0, "foreign": 0, "invalid": 0, "repeat": 0, "ahead": 0,
                       "unattributed": 0, "status_foreign": 0, "status_invalid": 0}

    def on_measurement(self, sample, payload, now: float, trusted: bool = True) -> str:
        if not trusted:
            verdict = FOREIGN
        else:
            floor = max([self.done, *self.measurements])
            verdict = self._index.judge(sample, floor)
        self.counts[verdict] += 1
        if verdict == ACCEPTED:
            self.measurements[sample] = (payload, now)
        return verdict

    def on_filter_status(self, sample, theta, trusted: bool = True, signal: float | None = None) -> bool:
        if not trusted:
            self.counts["status_foreign"] += 1
            return False
        ok = isinstance(sample, int) and sample >= 0 and isinstance(theta, float) and \
            math.isfinite(theta) and sample >= self.done - 1
        if not ok:
            self.counts["status_invalid"] += 1
            return False
        self.used[sample] = (theta, signal)
        return True

    def next(self, now: float) -> Due | None:
        """The next sample to account, or None while waiting (call after messages and on a timer)."""
        if not self.measurements:
            return None
        k = min(self.measurements)
        payload, since = self.measurements[k]
        signal = None
        if k == 0:
            theta, reason = None, ""
        elif (k - 1) in self.used:
            (theta, signal), reason = self.used[k - 1], ""
        elif len(self.measurements) > 1:
            theta, reason = None, f"no filter status for sample {k - 1}; the plant moved on"
        elif now - since >= self.status_timeout_s:
            theta, reason = None, f"no filter status for sample {k - 1} in {self.status_timeout_s} s"
        else:
            return None
        del self.measurements[k]
        self.done = k
        for j in [j for j in self.used if j < k - 1]:
            del self.used[j]
        if k > 0 and theta is None:
            self.counts["unattributed"] += 1
        return Due(k, payload, theta, reason, signal)
