"""The recorder's hot path: one rcl wait set over all recorded subscriptions, drained per wake-up.

Why not the executor: rclpy's Python executor rebuilds its wait set from every entity of the node
(subscriptions, their QoS event handlers, parameter services, timers) for each callback it runs, and
runs one callback per `spin_once`. For the recorder (~15 subscriptions, ~9 messages per lockstep
sample) that cost ~280 µs of CPU per message — more than any other process of the graph spends per
sample, on a 2-core machine where the loop competes for the same cores (measured with py-spy: 64 % of
the recorder's time in `wait_for_ready_callbacks`). Here one wait set is reused, and every ready
subscription is drained (`take_message` until empty) before waiting again; the executor keeps the
cold path (parameter services, timers, QoS events) and is ticked a few times a second.

The wait set is the one rclpy's own `wait_for_message` uses; the take is rcl's serialized take
through ctypes (glyco_ros/_rclpy_internals.py) rather than `take_message`, because only it gives the
publisher's GID with each message: sequence gaps are then counted per publisher (completeness.py),
and a message's size is known before it is copied, so one past `max_bytes` is handed over as
`on_message(None, info)` without its payload (the recorder notes it instead). Both rely on rclpy
internals, behind that module's version gate (requirements.txt pins rclpy).
"""
from __future__ import annotations

import time
from typing import Callable

from rclpy.subscription import Subscription

from glyco_ros._rclpy_internals import ExcludedGroup, SerializedTaker, WaitSet, rcl_pointer

OnMessage = Callable[[bytes | None, dict], None]   # info: timestamps, sequence, publisher_gid, size
Admit = Callable[[bytes, int], bool]               # (publisher GID, sequence number) -> copy it?


class TakeLoopGroup(ExcludedGroup):
    """Callback group for subscriptions served by `TakeLoop`: the executor never takes them (it
    would race the loop for messages), but still runs their QoS event handlers (incompatible QoS
    warnings), which share the group."""


class TakeLoop:
    """Waits on raw subscriptions of one context and hands each message to its handler, in order per
    subscription. Single-threaded: call `add` and `spin_once` from the same thread."""

    def __init__(self, context, max_take_per_wake: int = 500, max_bytes: int | None = None) -> None:
        self._context = context
        self._taker = SerializedTaker()
        self.max_bytes = max_bytes   # larger messages come without their payload (None = no bound)
        self.after_batch: Callable[[], None] | None = None   # once per wake-up that took messages
        self._entries: list[tuple[Subscription, OnMessage]] = []
        self._wait_set = None
        # per subscription: no topic starves the rest, and a flood's backlog leaves the executor
        # (the ~/flush service, timers) a turn between wake-ups
        self.max_take_per_wake = max_take_per_wake
        self.wakes = 0   # waits that found messages (the cost driver: ~50 µs of CPU each on a VM)
        self.taken = 0
        self.skipped = 0   # taken, not copied: left out by an `admit` (counted there)

    def add(self, subscription: Subscription, on_message: OnMessage,
            admit: Admit | None = None) -> None:
        """`admit(gid, sequence)` (optional): judged before the copy; False = not copied and
        `on_message` is not called, `admit` has accounted for it (the recorder's foreign rate
        budget: a flood costs one rcl take per message, not a copy and a write)."""
        if not subscription.raw:
            raise ValueError(f"{subscription.topic}: TakeLoop takes raw (serialised) messages only")
        if not isinstance(subscription.callback_group, TakeLoopGroup):
            raise ValueError(f"{subscription.topic}: not in a TakeLoopGroup, the executor would "
                             "take its messages too")
        self._entries.append((subscription, on_message, admit))
        self._wait_set = None  # sized for the subscriptions: rebuilt at the next wait

    def spin_once(self, timeout_s: float) -> int:
        """Wait up to `timeout_s` (0 = poll) for any subscription, drain the ready ones; returns the
        number of messages handed over."""
        if not self._entries:
            time.sleep(max(0.0, timeout_s))  # nothing to wait on yet: an empty rcl wait set is an error
            return 0
        if self._wait_set is None:
            self._wait_set = WaitSet(len(self._entries), 0, 0, 0, 0, 0,
                                            self._context.handle)
        wait_set = self._wait_set
        wait_set.clear_entities()
        for sub, _, _ in self._entries:
            wait_set.add_subscription(sub.handle)
        wait_set.wait(max(0, int(timeout_s * 1e9)))
        ready = wait_set.get_ready_entities("subscription")
        if not ready:
            return 0
        taken = 0
        bound = self.max_bytes
        for sub, on_message, admit in self._entries:
            if rcl_pointer(sub) not in ready:
                continue
            accept = None if bound is None else self._within_bound
            if admit is not None:
                # judged by GID before the copy; the sequence number comes with the take, so the
                # judgement sees it through `take_locked`'s info (set before `accept` is asked)
                accept = self._budget_accept(admit, bound)
            with sub.handle:
                pointer = rcl_pointer(sub)
                for _ in range(self.max_take_per_wake):
                    got = self._taker.take_locked(pointer, sub.topic_name, accept)
                    if got is None:
                        break
                    data, info = got
                    if data is None and (bound is None or info.size <= bound):
                        taken += 1          # left out by `admit`, which accounted for it
                        self.skipped += 1
                        continue
                    on_message(data, {"source_timestamp": info.source_timestamp_ns,
                                      "received_timestamp": info.received_timestamp_ns,
                                      "publication_sequence_number": info.publication_sequence_number,
                                      "publisher_gid": info.publisher_gid, "size": info.size})
                    taken += 1
        self.wakes += bool(taken)
        self.taken += taken
        if taken and self.after_batch is not None:
            self.after_batch()
        return taken

    def _budget_accept(self, admit: Admit, bound: int | None):
        info = self._taker.last_info

        def accept(gid: bytes, size: int) -> bool:
            if bound is not None and size > bound:
                return False          # oversized: handed over without its payload (a note)
            return admit(gid, info.publication_sequence_number)
        return accept

    def _within_bound(self, gid: bytes, size: int) -> bool:  # noqa: ARG002 - accept(gid, size)
        return size <= self.max_bytes
