"""When the adaptor asks the filter for θ, and what an answer means (plain Python).

Why a core: the request is the adaptor's only write into the loop, and its rules — ask whenever the
wanted θ is not in force (at sample 0 always: the filter's start value is not known yet), one
request at a time, a rejection or time-out retried only after a backoff that doubles in samples
(1, 2, 4, … `max_backoff`) and resets on success — are testable without a filter. The node does
the parameter-service call and reports the outcome here.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


@dataclass(frozen=True)
class Pending:
    sample: int
    theta: float
    since: float          # monotonic time the request was made


class ThetaRequest:
    def __init__(self, max_backoff: int = 64) -> None:
        self.max_backoff = max_backoff
        self.pending: Optional[Pending] = None
        self.in_force: Optional[float] = None    # θ the filter reported (or accepted) last
        self.retry_at = 0                        # first sample a failed request may be retried
        self.backoff = 1
        self.rejections = 0

    def due(self, sample: int, wanted: float) -> bool:
        """Ask at `sample` for `wanted`? Not while a request is in flight, nor before retry_at."""
        return self.pending is None and (sample == 0 or wanted != self.in_force) \
            and sample >= self.retry_at

    def start(self, sample: int, theta: float, now: float) -> None:
        if self.pending is not None:
            raise RuntimeError("a θ request is already in flight")
        self.pending = Pending(sample, float(theta), now)

    def expired(self, now: float, timeout_s: float) -> bool:
        """In flight for longer than `timeout_s` (a run-time parameter, so given at each check)."""
        return self.pending is not None and now - self.pending.since > timeout_s

    def accepted(self) -> Pending:
        """The filter took it: it is in force, the backoff starts again at one sample."""
        done, self.pending = self._take(), None
        self.in_force, self.backoff = done.theta, 1
        return done

    def failed(self) -> Pending:
        """Rejected, unanswered or the service missing: retry no sooner than `backoff` samples on."""
        done, self.pending = self._take(), None
        self.rejections += 1
        self.retry_at = done.sample + self.backoff
        self.backoff = min(self.backoff * 2, self.max_backoff)
        return done

    def _take(self) -> Pending:
        if self.pending is None:
            raise RuntimeError("no θ request in flight")
        return self.pending
