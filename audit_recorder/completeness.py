"""Messages that never reached the recorder, counted from gaps in the publishers' sequence numbers.

A complete audit trail must show its own holes. The recorder's readers are KEEP_LAST (node.py says
why not KEEP_ALL): if the recorder stalls for longer than its queue covers, or a reliable writer
drops unacknowledged samples from its own history, messages are lost before they are recorded —
silently, as far as DDS is concerned. The RTPS writer numbers its samples 1, 2, 3, …, and rmw hands
that number to the reader (`publication_sequence_number` in the message info), so a jump from n to
n + k + 1 means k messages lost.

The message info carries no publisher id, so gaps are counted only on topics with exactly one
publisher (every per-sample topic of the graph; not /diagnostics or /parameter_events, which every
node publishes). A number that goes down is a new or restarted publisher: it starts a new count.
The count is a lower bound: a gap is seen when the next message of the publisher arrives, so what is
lost at the very end of a run (or before the first message recorded) is not counted.
"""
from __future__ import annotations

from collections import Counter

SEQUENCE_UNSUPPORTED = 2**64 - 1  # RMW_MESSAGE_INFO_SEQUENCE_NUMBER_UNSUPPORTED
LOST_TOTAL_KEY = "audit_messages_lost_before_recording"   # metadata.yaml custom_data
LOST_BY_TOPIC_KEY = "audit_lost_by_topic"


class SequenceGaps:
    def __init__(self) -> None:
        self._last: dict[str, int] = {}
        self.lost: Counter[str] = Counter()

    def observe(self, topic: str, sequence: int | None, single_publisher: bool) -> int:
        """Account one recorded message; returns how many were lost just before it."""
        if sequence is None or sequence == SEQUENCE_UNSUPPORTED or not single_publisher:
            self._last.pop(topic, None)  # a count resumes only from a message it has seen
            return 0
        last = self._last.get(topic)
        self._last[topic] = sequence
        if last is None or sequence <= last:
            return 0
        lost = sequence - last - 1
        if lost:
            self.lost[topic] += lost
        return lost

    @property
    def total(self) -> int:
        return sum(self.lost.values())

    def describe(self) -> str:
        return "; ".join(f"{t}={n}" for t, n in sorted(self.lost.items())) or "-"

    def custom_data(self) -> dict[str, str]:
        """The counts as the bag's metadata.yaml custom_data stores them."""
        return {LOST_TOTAL_KEY: str(self.total), LOST_BY_TOPIC_KEY: self.describe()}
