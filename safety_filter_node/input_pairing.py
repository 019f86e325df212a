"""The filter's input pairing: which measurement it answers, with which u_desired, and when (plain Python).

Measurements carry their sample index k; `u_desired` is a plain std_msgs/Float64 (so any controller
can drive the plant) and carries none. The rules, each with a unit test:

- a measurement is taken only from the plant's publisher (`trusted`), with a finite index above the
  last one answered; an index far ahead of it (> `max_ahead`) is taken only when the next
  measurement confirms it (k, k+1 from the trusted plant: the plant really moved on, e.g. after an
  outage) — a single stray index cannot switch the filter off. A newer measurement supersedes one
  still waiting (the plant has already stepped past it).
- a u_desired received while measurement k waits is k's answer; a second one for the same k
  replaces it (the first was a late answer to k-1 that arrived after k's measurement).
- a u_desired received while nothing waits is held as the early answer to the next measurement
  (it overtook it on the wire, or the executor took it first). If the last sample was decided
  without one, it may instead be the late answer to that sample: it is judged when the next
  measurement comes, and dropped as late if it came more than `early_window_s` before it (an
  answer to that measurement cannot precede it by more than delivery jitter). Dropping it at once
  was wrong: a controller whose every answer is taken just before its measurement (a respawned
  one, seen in the fault matrix) then lost every answer and the filter fell back for good. Within
  2 samples of a sample decided without an answer, an early answer is used only after `grace_s`
  unless a newer one arrives (that newer one is the real answer, the early one was late): this
  brings a controller that was late back in step. Otherwise it is used at once (no wait in
  normal operation).
- lockstep: sample k is computed once it has its u_desired and (with `wait_for_adaptor`) the
  adaptor's status for k; if either is missing for `stale_timeout_s`, it is computed anyway —
  without a u_desired that is the filter's certified fallback, never a pass-through.
- real time: computed on arrival with the latest u_desired if it is younger than `stale_timeout_s`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from glyco_ros.sample_index import ACCEPTED, AHEAD, INVALID, REPEAT, SampleIndexGuard

FOREIGN = "foreign"
LATE = "late"
SUPERSEDED = "superseded"    # a measurement that waited, replaced by a newer one before it was answered
REJECTIONS = (FOREIGN, INVALID, AHEAD, LATE)


@dataclass(frozen=True)
class PairingConfig:
    lockstep: bool = True
    stale_timeout_s: float = 2.0
    wait_for_adaptor: bool = False
    grace_s: float = 0.02
    max_ahead: int = 12
    early_window_s: float = 0.25


@dataclass(frozen=True)
class Decision:
    """Compute sample `sample` with `u_d` (NaN: none arrived in time, the fallback is used)."""

    sample: int
    u_d: float
    stale: bool          # no u_desired in time
    reason: str          # "" | why it was computed without waiting for everything


@dataclass
class _Pending:
    sample: int
    since: float
    payload: object


@dataclass
class InputPairing:
    config: PairingConfig = field(default_factory=PairingConfig)

    def __post_init__(self):
        self.last_answered = -1
        self.current: _Pending | None = None
        self.u_current: tuple[float, float] | None = None     # (u_d, arrival) for current sample
        self.u_early: tuple[float, float] | None = None       # (u_d, arrival) before its measurement
        self.last_was_stale = False
        self.since_stale = 10**9       # decisions since the last one made without a u_desired
        self.adaptor_sample = -1
        self._index = SampleIndexGuard(self.config.max_ahead)
        self.u_latest: tuple[float, float] | None = None      # real time: the freshest u_desired
        self.counts = {k: 0 for k in (ACCEPTED, FOREIGN, INVALID, REPEAT, AHEAD, LATE, SUPERSEDED)}
        self.u_counts = {k: 0 for k in (ACCEPTED, FOREIGN, INVALID, LATE)}

    # ------------------------------------------------------------------ messages
    def on_measurement(self, sample, now: float, payload=None, trusted: bool = True) -> str:
        verdict = self._judge_measurement(sample, now, trusted)
        self.counts[verdict] += 1
        if verdict == ACCEPTED:
            if self.current is not None:
                self.counts[SUPERSEDED] += 1
            self.current = _Pending(int(sample), now, payload)
            early, self.u_early, self.u_current = self.u_early, None, None
            if early is not None and self.last_was_stale and \
                    now - early[1] > self.config.early_window_s:
                self.u_counts[LATE] += 1           # the late answer to the sample that fell back
            elif early is not None:
                self.u_current = early
        return verdict

    def _judge_measurement(self, sample, now: float, trusted: bool) -> str:
        if not trusted:
            return FOREIGN
        floor = max(self.last_answered, self.current.sample if self.current else -1)
        return self._index.judge(sample, floor)

    def on_u_desired(self, u, now: float, trusted: bool = True) -> str:
        if not trusted:
            verdict = FOREIGN
        elif isinstance(u, bool) or not isinstance(u, (int, float)):
            verdict = INVALID      # NaN, ±Inf, out of range: the controller's answer all the same;
                                   # the filter core flags it and answers with its fallback at once
        elif not self.config.lockstep:
            self.u_latest = (float(u), now)
            verdict = ACCEPTED
        elif self.current is not None:
            if self.u_current is not None:
                self.u_counts[LATE] += 1           # the earlier one was a late answer
            self.u_current = (float(u), now)
            verdict = ACCEPTED
        else:
            if self.u_early is not None:
                self.u_counts[LATE] += 1
            self.u_early = (float(u), now)
            verdict = ACCEPTED
        self.u_counts[verdict] += 1
        return verdict

    def on_adaptor_status(self, sample) -> None:
        if isinstance(sample, int) and not isinstance(sample, bool) and sample >= 0:
            floor = max(self.last_answered, self.current.sample if self.current else -1)
            if sample <= floor + 1:                 # a status far ahead would skip the wait forever
                self.adaptor_sample = max(self.adaptor_sample, sample)

    # ------------------------------------------------------------------ deciding
    def due(self, now: float) -> Decision | None:
        """The decision to compute now, if any (call after every message and on a timer)."""
        c, cfg = self.current, self.config
        if c is None:
            return None
        if not cfg.lockstep:
            fresh = self.u_latest is not None and now - self.u_latest[1] <= cfg.stale_timeout_s
            return self._decide(self.u_latest[0] if fresh else math.nan, not fresh,
                                "" if fresh else "u_desired stale")
        adaptor_ok = not cfg.wait_for_adaptor or self.adaptor_sample >= c.sample
        waited = now - c.since
        if self.u_current is not None and adaptor_ok:
            # an early answer is ambiguous only shortly after a sample went without one (then it may
            # be a late answer to the previous sample): only then wait the grace for a newer one
            early = self.u_current[1] < c.since and self.since_stale <= 2
            if not early or waited >= cfg.grace_s:
                return self._decide(self.u_current[0], False, "")
            return None
        if waited >= cfg.stale_timeout_s:
            if self.u_current is None:
                return self._decide(math.nan, True, f"no u_desired for {cfg.stale_timeout_s} s")
            return self._decide(self.u_current[0], False,
                                f"no margin_adaptor status for {cfg.stale_timeout_s} s")
        return None

    def _decide(self, u_d: float, stale: bool, reason: str) -> Decision:
        c = self.current
        self.current, self.u_current = None, None
        self.last_answered = c.sample
        self.last_was_stale = stale
        self.since_stale = 0 if stale else self.since_stale + 1
        return Decision(c.sample, u_d, stale, reason)

    @property
    def waiting_payload(self):
        return None if self.current is None else self.current.payload

    def next_deadline(self, now: float) -> float | None:
        """Seconds until `due` may change its answer without a message (for a one-shot timer)."""
        c = self.current
        if c is None:
            return None
        t = c.since + self.config.stale_timeout_s
        if self.u_current is not None and self.u_current[1] < c.since and self.since_stale <= 2:
            t = min(t, c.since + self.config.grace_s)
        return max(0.0, t - now)
