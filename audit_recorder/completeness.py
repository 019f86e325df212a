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
