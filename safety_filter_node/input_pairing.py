"""The filter's input pairing: which measurement it answers, with which u_desired, and when (plain Python).

Measurements carry their sample index k. `u_desired` comes as the controller sends it
(`u_desired_type`, decoded by answer_msg.py): unstamped (std_msgs/Float64, Float64MultiArray) it
carries no sample and is paired by arrival; stamped (sensor_msgs/JointState with the measurement's
header.stamp or a `sample` entry) it names the sample it answers and pairs exactly. An answer
came before its measurement only if it was both published (the DDS source timestamps, `sent`) and
taken before it: an answer may overtake its measurement on the way (seen: 6 of 60 of a controller
that reads `measurement` itself, on a loaded host), and two hosts' clocks may differ. The rules,
each with a unit test:

- a measurement is taken only from the plant's publisher (`trusted`), with a finite index above the
  last one answered; an index far ahead of it (> `max_ahead`) is taken only when the next
  measurement confirms it (k, k+1 from the trusted plant: the plant really moved on, e.g. after an
  outage) — a single stray index cannot switch the filter off. A newer measurement supersedes one
  still waiting (the plant has already stepped past it).
- unstamped, lockstep: a u_desired received while measurement k waits is k's answer; a second one
  for the same k replaces it (the first was a late answer to k-1 that arrived after k's measurement).
- unstamped, lockstep: a u_desired received while nothing waits is held as the early answer to the
  next measurement (it overtook it on the wire). If the last sample was decided
  without one, it may instead be the late answer to that sample: it is judged when the next
  measurement comes, and dropped as late if it came more than `early_window_s` before it (an
  answer to that measurement cannot precede it by more than delivery jitter). Dropping it at once
  was wrong: a controller whose every answer is taken just before its measurement (a respawned
  one, seen in the fault matrix) then lost every answer and the filter fell back for good. Within
  2 samples of a sample decided without an answer, an early answer is used only after `grace_s`
  unless a newer one arrives (that newer one is the real answer, the early one was late): this
  brings a controller that was late back in step. Otherwise it is used at once (no wait in
  normal operation).
- unstamped, `answer_settle_s` > 0 (a periodic controller: it publishes its latest command on a
  timer): after measurement k the filter waits that long and uses the newest answer received.
- stamped: an answer for the waiting sample is its answer (a repeat replaces it); one for an older
  sample is dropped: a repeat of the answer that sample was decided on (a controller on a timer)
  is only counted, any other is stale (it came too late); one for a sample not measured yet is
  held for it.
- lockstep: sample k is computed once it has its u_desired and (with `wait_for_adaptor`) the
  adaptor's status for k; if either is missing for `stale_timeout_s`, it is computed anyway —
  without a u_desired that is the filter's certified fallback, never a pass-through.
- real time: the plant steps on its own clock, so the filter waits for an answer published after
  measurement k (stamped: the answer to k) up to `answer_deadline_s` (well inside the plant's
  period), for the very first answer up to `stale_timeout_s`; then it uses the newest answer if it
  is younger than `stale_timeout_s` (stamped: none), else the fallback.

Staleness is counted, never silent: `stale_answers` are samples decided on an answer published
before their measurement (unstamped: what the filter can observe of a controller one sample behind:
such an answer cannot be to this measurement) and, stamped, answers that came too late for their
sample; each Decision says `early` for its own sample.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from glyco_ros.sample_index import ACCEPTED, AHEAD, INVALID, REPEAT, SampleIndexGuard

FOREIGN = "foreign"
LATE = "late"
STALE = "stale"              # stamped: an answer for a sample already decided (or passed)
SUPERSEDED = "superseded"    # a measurement that waited, replaced by a newer one before it was answered
REJECTIONS = (FOREIGN, INVALID, AHEAD, LATE)
MAX_HELD = 64                # stamped answers held for samples not measured yet (the oldest go first)


@dataclass(frozen=True)
class PairingConfig:
    lockstep: bool = True
    stale_timeout_s: float = 2.0
    wait_for_adaptor: bool = False
    grace_s: float = 0.02
    max_ahead: int = 12
    early_window_s: float = 0.25
    stamped: bool = False           # answers name their sample (JointState): exact pairing
    answer_settle_s: float = 0.0    # unstamped: wait this long after the measurement, use the newest
    answer_deadline_s: float = 1.0  # real time: wait at most this long for an answer to k


@dataclass(frozen=True)
class Decision:
    """Compute sample `sample` with `u_d` (NaN: none arrived in time, the fallback is used)."""

    sample: int
    u_d: float
    stale: bool          # no u_desired in time
    reason: str          # "" | why it was computed without waiting for everything
    early: bool = False  # the answer used was published before this sample's measurement was


@dataclass
class _Pending:
    sample: int
    since: float
    payload: object
    stamp: int | None = None
    sent: float = 0.0           # when the plant published it (the clock of `since`)


def _before(answer: tuple, c: _Pending) -> bool:
    """The answer came before measurement c: published before it AND taken before it (either order
    alone misleads: an answer may overtake its measurement, and hosts' clocks may differ)."""
    return answer[2] < c.sent and answer[1] < c.since


@dataclass
class InputPairing:
    config: PairingConfig = field(default_factory=PairingConfig)

    def __post_init__(self):
        self.last_answered = -1
        self.last_stamp: int | None = None    # the stamp of the newest measurement taken
        self.current: _Pending | None = None
        # answers are (u_d, arrival, sent): `sent` is when the controller published it
        self.u_current: tuple | None = None      # for the current sample
        self.u_early: tuple | None = None        # received before its measurement
        self.u_latest: tuple | None = None       # the newest u_desired accepted
        self.held: dict[tuple, tuple] = {}       # stamped, for a future sample
        self.answered: deque = deque(maxlen=2 * MAX_HELD)     # stamped: keys decided on their answer
        self.last_was_stale = False
        self.since_stale = 10**9       # decisions since the last one made without a u_desired
        self.adaptor_sample = -1
        self._index = SampleIndexGuard(self.config.max_ahead)
        self.counts = {k: 0 for k in (ACCEPTED, FOREIGN, INVALID, REPEAT, AHEAD, LATE, SUPERSEDED)}
        self.u_counts = {k: 0 for k in (ACCEPTED, FOREIGN, INVALID, LATE, STALE, REPEAT)}
        # what the run reports of the controller (summary.json `controller`)
        self.decisions = 0
        self.stale_answers = 0          # decided on an early answer (unstamped) + STALE (stamped)
        self.samples_without_answer = 0

    # ------------------------------------------------------------------ messages
    def on_measurement(self, sample, now: float, payload=None, trusted: bool = True,
                       stamp: int | None = None, sent: float | None = None) -> str:
        """`stamp`: the measurement's header stamp (ns) a stamped answer may name instead of k;
        `sent`: when the plant published it, on the clock of `now` (default: now)."""
        verdict = self._judge_measurement(sample, now, trusted)
        self.counts[verdict] += 1
        if verdict == ACCEPTED:
            if self.current is not None:
                self.counts[SUPERSEDED] += 1
            self.current = _Pending(int(sample), now, payload, stamp, now if sent is None else sent)
            self.last_stamp = stamp
            early, self.u_early, self.u_current = self.u_early, None, None
            if self.config.stamped:
                self.u_current = self._take_held(int(sample), stamp)
            elif early is not None and self.last_was_stale and \
                    now - early[1] > self.config.early_window_s:
                self.u_counts[LATE] += 1           # the late answer to the sample that fell back
            elif early is not None:
                self.u_current = early
        return verdict

    def _judge_measurement(self, sample, now: float, trusted: bool) -> str:
        if not trusted:
            return FOREIGN
        return self._index.judge(sample, self._floor())

    def _floor(self) -> int:
        return max(self.last_answered, self.current.sample if self.current else -1)

    def on_u_desired(self, u, now: float, trusted: bool = True, sample=None, stamp=None,
                     sent: float | None = None) -> str:
        """One answer of the controller, received at `now` and published at `sent` (default: now).
        Stamped answers name the sample they answer by `sample` (k) or `stamp` (the measurement's
        header stamp, ns). `u` None: an answer that could not be read (counted invalid)."""
        sent = now if sent is None else sent
        if not trusted:
            verdict = FOREIGN
        elif isinstance(u, bool) or not isinstance(u, (int, float)):
            verdict = INVALID      # NaN, ±Inf, out of range: the controller's answer all the same;
                                   # the filter core flags it and answers with its fallback at once
        elif self.config.stamped:
            verdict = self._on_stamped((float(u), now, sent), sample, stamp)
        elif not self.config.lockstep:
            verdict = ACCEPTED                     # real time: the newest one (u_latest) decides
        else:
            # a replaced answer was a late one, unless a periodic controller repeats itself (settle)
            replaced = self.u_current if self.current is not None else self.u_early
            if replaced is not None and self.config.answer_settle_s <= 0:
                self.u_counts[LATE] += 1
            if self.current is not None:
                self.u_current = (float(u), now, sent)
            else:
                self.u_early = (float(u), now, sent)
            verdict = ACCEPTED
        if verdict == ACCEPTED:
            self.u_latest = (float(u), now, sent)
        self.u_counts[verdict] += 1
        return verdict

    def _on_stamped(self, answer: tuple, sample, stamp) -> str:
        if sample is not None:
            if isinstance(sample, bool) or not isinstance(sample, int) or sample < 0:
                return INVALID
            key, k = ("k", sample), sample
        elif isinstance(stamp, int) and not isinstance(stamp, bool) and stamp >= 0:
            key, k = ("t", stamp), None
        else:
            return INVALID
        c = self.current
        if c is not None and (k == c.sample if k is not None else stamp == c.stamp):
            self.u_current = answer                 # a repeat of the same answer replaces it
            return ACCEPTED
        older = k <= self._floor() if k is not None else \
            self.last_stamp is not None and stamp <= self.last_stamp
        if older and key in self.answered:
            return REPEAT             # a periodic controller repeating an answer already used
        if older:
            self.stale_answers += 1                 # too late for its sample: never used
            return STALE
        self.held[key] = answer
        while len(self.held) > MAX_HELD:
            self.held.pop(next(iter(self.held)))
        return ACCEPTED

    def _take_held(self, sample: int, stamp: int | None):
        """The held answer for the sample just measured; answers held for older ones are stale."""
        mine = self.held.pop(("k", sample), None) or \
            (self.held.pop(("t", stamp), None) if stamp is not None else None)
        for key in [key for key in self.held
                    if (key[0] == "k" and key[1] < sample) or
                    (key[0] == "t" and stamp is not None and key[1] < stamp)]:
            del self.held[key]
            self.stale_answers += 1                 # counted once, as an answer when it came
        return mine

    def on_adaptor_status(self, sample) -> None:
        if isinstance(sample, int) and not isinstance(sample, bool) and sample >= 0:
            if sample <= self._floor() + 1:        # a status far ahead would skip the wait forever
                self.adaptor_sample = max(self.adaptor_sample, sample)

    # ------------------------------------------------------------------ deciding
    def due(self, now: float) -> Decision | None:
        """The decision to compute now, if any (call after every message and on a timer)."""
        c, cfg = self.current, self.config
        if c is None:
            return None
        waited = now - c.since
        if not cfg.lockstep:
            return self._due_realtime(c, now, waited)
        adaptor_ok = not cfg.wait_for_adaptor or self.adaptor_sample >= c.sample
        settle = cfg.answer_settle_s if not cfg.stamped else 0.0
        if self.u_current is not None and adaptor_ok:
            # an early answer is ambiguous only shortly after a sample went without one (then it may
            # be a late answer to the previous sample): only then wait the grace for a newer one
            early = self.u_current[1] < c.since and self.since_stale <= 2 and settle <= 0
            if settle > 0 and waited < settle:
                return None                         # a periodic controller: the newest after the settle
            if not early or waited >= cfg.grace_s:
                return self._decide(self.u_current, "")
            return None
        if waited >= cfg.stale_timeout_s:
            if self.u_current is None:
                return self._decide(None, f"no u_desired for {cfg.stale_timeout_s} s")
            return self._decide(self.u_current, f"no margin_adaptor status for {cfg.stale_timeout_s} s")
        return None

    def _due_realtime(self, c: _Pending, now: float, waited: float) -> Decision | None:
        cfg = self.config
        if cfg.stamped:
            if self.u_current is not None:
                return self._decide(self.u_current, "")
        else:
            fresh = self.u_latest is not None and not _before(self.u_latest, c)
            if fresh and waited >= cfg.answer_settle_s:
                return self._decide(self.u_latest, "")
        limit = self._realtime_limit()
        if waited < limit:
            return None
        if not cfg.stamped and self.u_latest is not None and \
                now - self.u_latest[1] <= cfg.stale_timeout_s:
            return self._decide(self.u_latest, "")   # no newer answer in time: the latest one
        what = f"no answer to sample {c.sample}" if cfg.stamped else "no fresh u_desired"
        return self._decide(None, f"{what} within {limit} s")

    def _realtime_limit(self) -> float:
        """Real time: how long a measurement waits for its answer (the very first: the stale timeout)."""
        cfg = self.config
        first = self.u_latest is None and self.decisions == 0 and self.counts[SUPERSEDED] == 0
        return max(cfg.stale_timeout_s if first else cfg.answer_deadline_s, cfg.answer_settle_s)

    def _decide(self, answer: tuple | None, reason: str) -> Decision:
        c = self.current
        self.current, self.u_current = None, None
        self.last_answered = c.sample
        stale = answer is None
        early = answer is not None and _before(answer, c)
        if self.config.stamped and not stale:
            self.answered.extend([("k", c.sample)] + ([("t", c.stamp)] if c.stamp is not None else []))
        self.last_was_stale = stale
        self.since_stale = 0 if stale else self.since_stale + 1
        self.decisions += 1
        self.samples_without_answer += int(stale)
        self.stale_answers += int(early and not self.config.stamped)
        return Decision(c.sample, math.nan if stale else answer[0], stale, reason, early)

    @property
    def waiting_payload(self):
        return None if self.current is None else self.current.payload

    @property
    def answers(self) -> int:
        """Answers of the controller taken (NaN ones included; stamped: stale ones and repeats too)."""
        return self.u_counts[ACCEPTED] + self.u_counts[STALE] + self.u_counts[REPEAT]

    @property
    def answers_per_sample(self) -> float:
        """Answers per measurement taken (not per decision: a superseded one counts too)."""
        return self.answers / max(1, self.counts[ACCEPTED])

    def next_deadline(self, now: float) -> float | None:
        """Seconds until `due` may change its answer without a message (for a one-shot timer). At
        the main deadline `due` decides whatever came; a settle window or grace only counts while
        it is ahead (past it, what is missing is a message, e.g. the adaptor's status)."""
        c, cfg = self.current, self.config
        if c is None:
            return None
        settle = cfg.answer_settle_s if not cfg.stamped else 0.0
        if not cfg.lockstep:
            t = c.since + self._realtime_limit()
            fresh = self.u_latest is not None and not _before(self.u_latest, c)
            early = [c.since + settle] if settle > 0 and fresh and not cfg.stamped else []
        else:
            t = c.since + cfg.stale_timeout_s
            early = []
            if self.u_current is not None and settle > 0:
                early = [c.since + settle]
            elif self.u_current is not None and self.u_current[1] < c.since and self.since_stale <= 2:
                early = [c.since + cfg.grace_s]
        t = min([t] + [e for e in early if e > now])
        return max(0.0, t - now)
