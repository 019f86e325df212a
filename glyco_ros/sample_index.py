"""Which measurement sample indices a subscriber believes (plain Python; filter and adaptor share it).

The plant's indices rise by one per step. A subscriber takes an index above the last one it holds;
an index far ahead (> `max_ahead`) is believed only when the next message confirms it (k, then k+1),
so one stray message (a foreign or corrupted index such as 1e9) cannot make every later real sample
look like a repeat and switch the subscriber off — while a plant that really moved on (after an
outage) is followed from its second message.
"""
from __future__ import annotations

ACCEPTED = "accepted"
INVALID = "invalid"
REPEAT = "repeat"     # at or below the last index held: a latched re-delivery, not an error
AHEAD = "ahead"


class SampleIndexGuard:
    def __init__(self, max_ahead: int = 12) -> None:
        self.max_ahead = int(max_ahead)
        self._far: int | None = None

    def judge(self, sample, floor: int) -> str:
        """Verdict for `sample` given the highest index already held (`floor`, -1 = none)."""
        if not isinstance(sample, int) or isinstance(sample, bool) or sample < 0:
            return INVALID
        if sample <= floor:
            return REPEAT
        if floor >= 0 and sample > floor + self.max_ahead:
            if self._far is not None and sample == self._far + 1:
                self._far = None
                return ACCEPTED
            self._far = sample
            return AHEAD
        self._far = None
        return ACCEPTED
