"""The live view's bag source: what the audit recorder on this host writes, no DDS reader at all.

The default wherever the audit recorder runs on the same host (`--live-source auto`): the view
follows the bag the recorder is writing (audit_recorder/bag_tail.py: every message is its own
flushed MCAP chunk, so it is in the page cache once the recorder's `write()` returns) and never joins
the DDS network: no participant, no reader, so no writer of the loop sends it anything and no DDS
thread of the view wakes per message. What the operator sees is then exactly what is on record,
~1/rate later. The view only reads the bag's files; it cannot slow, block or alter the recorder.
"""
from __future__ import annotations

import time
from collections import deque
from pathlib import Path

from glyco_guard.live.source import GLOBAL_TOPICS, SHARED_DEPTH, Source


class BagSource(Source):
    """The newest recorded message per watched topic at each poll, no ROS node."""

    name = "bag"

    def __init__(self, view, bag_root) -> None:
        from audit_recorder.bag_tail import BagTail

        super().__init__(view)
        self.bag_tail = BagTail(Path(bag_root))
        self._pending: dict = {}          # topic -> deque of (data, log_time) never forwarded
        self._recent: dict = {}           # topic -> deque of its newest (data, log_time)
        self._handlers: dict = {}         # topic -> on_message
        self._depths = {t: SHARED_DEPTH for t in GLOBAL_TOPICS}   # several writers share them

    def run(self) -> None:
        view = self.view
        try:
            for rel, msgtype in view.core_topics.items():
                view.advertise(view.absolute(rel), msgtype, None)
        except Exception as exc:  # noqa: BLE001 - reported; the bag may still show them
            view.errors.append(f"live view: {exc}")
        view.started()
        pacer = view.pacer
        pacer.restart()
        try:
            while not view._stop.wait(pacer.wait_s()):
                began = time.monotonic()
                self.poll()
                pacer.polled(began)
            self.poll()              # stopping: what the recorder wrote since the last poll
        except Exception as exc:  # noqa: BLE001 - a bug or an unreadable file: say so
            view.errors.append(f"live view stopped: {type(exc).__name__}: {exc}")
        finally:
            view.cpu_s = time.thread_time()
            self.bag_tail.close()

    def advertised(self, topic: str, msgtype: str, channel, qos) -> None:
        pass                          # read from the bag, never from DDS

    def stats(self) -> dict:
        return {"bag_bytes_read": self.bag_tail.bytes_read}

    def poll(self) -> None:
        """Read what the recorder appended (only while someone watches: unwatched, the view reads
        nothing and the backlog is read at the first poll after a client subscribes), forward
        each watched topic's messages not forwarded before (its newest `_depths`), and hand a
        channel nobody watched until now the topic's newest at once (as a latched topic would).

        Each message goes out at most once per channel: a channel is only ever logged while our
        book (`view._demand`) says a client watches it, so a channel newly watched has sent nothing
        since nobody watched it, and the replay goes to that channel only."""
        view = self.view
        view.wakes += 1
        joined = view.take_demand()
        wanted = {t for t in view._channels if view.wanted(t)}
        if not wanted:
            return
        for topic, messages in self.bag_tail.read_newest(self._depths).items():
            if self._take(topic, messages):
                if view.wanted(topic):
                    wanted.add(topic)
        for topic in sorted(wanted):
            on_message = self._handlers.get(topic)
            if on_message is None:
                on_message = self._handlers[topic] = view.handler(
                    topic, view._channels[topic], view._specs.get(topic, ""))
            pending = self._pending.get(topic)
            if pending:
                for data, t in pending:
                    on_message(data, {"received_timestamp": t})
                pending.clear()
                continue
            only = joined & {topic, view.derived_of(topic)}
            if only:
                for data, t in self._recent.get(topic, ()):
                    on_message(data, {"received_timestamp": t}, only)

    def _take(self, topic: str, messages) -> bool:
        """Keep `topic`'s new messages for the forwarding; True if its channel is new (advertised now)."""
        view = self.view
        new = False
        if topic not in view._channels:
            prefix = view.namespace.rstrip("/") + "/"
            if not (topic.startswith(prefix) or topic in GLOBAL_TOPICS):
                return False
            try:
                view.advertise(topic, messages[-1].msgtype, None)
            except Exception as exc:  # noqa: BLE001 - not a Jazzy type: not shown, say so once
                view.errors.append(f"live view: {topic}: {exc}")
                view._channels[topic] = None
                return False
            new = True
        if view._channels[topic] is None:
            return False
        depth = self._depths.get(topic, 1)
        pending = self._pending.get(topic)
        if pending is None:
            pending = self._pending[topic] = deque(maxlen=depth)
            self._recent[topic] = deque(maxlen=depth)
        got = [(m.data, m.log_time) for m in messages]
        pending.extend(got)
        self._recent[topic].extend(got)
        return new
