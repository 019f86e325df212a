"""Messages that never reached the recorder, counted from gaps in each publisher's sequence numbers.

A complete audit trail must show its own holes. The recorder's readers are KEEP_LAST (node.py says
why not KEEP_ALL): if the recorder stalls for longer than its queue covers, if a flood from another
writer on the topic pushes samples out of the reader's history (KEEP_LAST is per reader, shared by
every writer of a topic), or a reliable writer drops unacknowledged samples from its own history,
messages are lost before they are recorded — silently, as far as DDS is concerned. The RTPS writer
numbers its samples 1, 2, 3, …, and rmw hands that number and the writer's GID to the reader
(take_loop.py takes both), so a jump from n to n + k + 1 of one publisher means k of its messages lost.

Counted per (topic, publisher GID), so a topic with several publishers is counted too: a foreign
flood on `measurement` no longer hides the plant's own losses there (the count by topic used to
skip every topic with more than one publisher, and said 0). A number that goes down is a restarted
writer (a new count). The count is a lower bound: a gap is seen when the next message of that
publisher arrives, so what is lost at the very end of a run (or before its first message) is not.
"""
from __future__ import annotations

from collections import Counter

SEQUENCE_UNSUPPORTED = 2**64 - 1  # RMW_MESSAGE_INFO_SEQUENCE_NUMBER_UNSUPPORTED
LOST_TOTAL_KEY = "audit_messages_lost_before_recording"   # metadata.yaml custom_data
LOST_BY_TOPIC_KEY = "audit_lost_by_topic"
LOST_BY_PUBLISHER_KEY = "audit_lost_by_publisher"
REFUSED_KEY = "audit_refused_oversized"                   # recorded as a note, not the payload
BUDGET_KEY = "audit_foreign_not_recorded_rate_budget"      # a foreign writer past its rate budget


class SequenceGaps:
    def __init__(self) -> None:
        self._last: dict[tuple[str, bytes], int] = {}
        self.lost: Counter[str] = Counter()
        self.lost_by_publisher: Counter[tuple[str, bytes]] = Counter()
        self.names: dict[bytes, str] = {}     # publisher GID -> node name, as the graph gave it

    def observe(self, topic: str, sequence: int | None, publisher: bytes | None) -> int:
        """Account one message of `publisher` (its GID; None = unknown: not counted) on `topic`;
        returns how many of that publisher's messages were lost just before it."""
        if sequence is None or sequence == SEQUENCE_UNSUPPORTED or publisher is None:
            return 0
        key = (topic, publisher)
        last = self._last.get(key)
        self._last[key] = sequence
        if last is None or sequence <= last:
            return 0
        lost = sequence - last - 1
        if lost:
            self.lost[topic] += lost
            self.lost_by_publisher[key] += lost
        return lost

    @property
    def total(self) -> int:
        return sum(self.lost.values())

    def describe(self) -> str:
        return "; ".join(f"{t}={n}" for t, n in sorted(self.lost.items())) or "-"

    def describe_publishers(self) -> str:
        """'topic from node (gid …)=n; …': whose messages were lost."""
        return "; ".join(f"{t} from {self.names.get(g, '<unknown>')} (gid {g.hex()})={n}"
                         for (t, g), n in sorted(self.lost_by_publisher.items())) or "-"

    def custom_data(self) -> dict[str, str]:
        """The counts as the bag's metadata.yaml custom_data stores them."""
        return {LOST_TOTAL_KEY: str(self.total), LOST_BY_TOPIC_KEY: self.describe(),
                LOST_BY_PUBLISHER_KEY: self.describe_publishers()}


class ForeignRateBudget:
    """A foreign writer's messages are recorded up to `per_second` per (topic, publisher GID) and
    second; the rest are counted and named ("foreign, not recorded: rate budget"), never copied.

    Why: a foreign node flooding the graph's topics at 1 kHz made the recorder copy, hash and write
    every copy (~11 % of a core) and shared its reader queue with the real writers, whose messages
    it then lost (3-51 per run). Which writers are the graph's own is `is_own(topic, gid)` (the
    topic's declared writer node, graph_topics.WRITERS); an own writer is never budgeted, so the
    record of what the graph did stays complete; a foreign one's messages are all accounted: the
    first ones per second in the bag, the others by count in metadata.yaml and diagnostics."""

    def __init__(self, per_second: int, is_own) -> None:
        self.per_second = per_second
        self._is_own = is_own                  # (topic, gid) -> True / False / None (not known yet)
        self._own: dict[tuple[str, bytes], bool] = {}
        self._window: dict[tuple[str, bytes], list] = {}   # key -> [window start, recorded in it]
        self.not_recorded: Counter[tuple[str, bytes]] = Counter()

    def admit(self, topic: str, gid: bytes, now: float) -> bool:
        """Record this message? False: counted here as not recorded (the caller drops it)."""
        key = (topic, gid)
        own = self._own.get(key)
        if own is None:
            own = self._is_own(topic, gid)
            if own is None:              # its node not known yet: record it (judged later)
                return True
            self._own[key] = own
        if own or self.per_second <= 0:
            return True
        window = self._window.get(key)
        if window is None or now - window[0] >= 1.0:
            self._window[key] = window = [now, 0]
        if window[1] < self.per_second:
            window[1] += 1
            return True
        self.not_recorded[key] += 1
        return False

    @property
    def total(self) -> int:
        return sum(self.not_recorded.values())

    def by_topic(self) -> dict[str, int]:
        out: Counter[str] = Counter()
        for (topic, _), n in self.not_recorded.items():
            out[topic] += n
        return dict(out)

    def describe(self, names: dict[bytes, str]) -> str:
        """'topic from node (gid …)=n; …': whose messages the budget left out of the bag."""
        return "; ".join(f"{t} from {names.get(g, '<unknown>')} (gid {g.hex()})={n}"
                         for (t, g), n in sorted(self.not_recorded.items())) or "-"
