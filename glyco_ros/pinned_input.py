"""Subscriptions that accept messages only from a pinned publisher, identified by its DDS GID.

Why: a safety-critical input (e.g. the plant's `u_applied`) must come from one known node (the
safety filter); a second publisher on the topic, by mistake or otherwise, must be rejected and
reported by node name and GID instead of silently driving the plant. rclpy 7.1 (Jazzy) hands out
message info without the publisher GID, but rcl's `rmw_message_info_t` has it, so messages are
taken here through ctypes with `rcl_take_serialized_message` and deserialized with
`rclpy.serialization` (one extra copy of the CDR bytes per message).

Threading: the subscription sits in an `ExcludedGroup` (the executor never takes it); a Waitable
lets the executor wait on the subscription and take it through ctypes itself: no second thread, no
hand-over, about the cost of a plain subscription (bench/pinned_input.py). All node logic stays in
the executor thread. The take itself (ctypes, the C layouts of rcl/rmw/rcutils of Jazzy) and every
other rclpy internal used here are in _rclpy_internals.py, behind its version gate.

Floods and oversized messages (issue #24): the publisher is judged from the GID and the size that
the take gives before the message is copied, and only an accepted message is deserialised. A message
above `max_bytes` is refused uncopied (counted in `oversized`, and reported through `on_foreign`
naming its sender and size). A GID whose node is not the allowed one is foreign for good: the take
then drops its messages at once (one rcl take, no copy, no deserialisation) and hands their count to the executor every FOLD_PERIOD_S, where `on_foreign(None, info, name)` runs
once per message, so every count stays exact. Each wake-up takes at most MAX_TAKE_PER_WAKE messages:
a flood costs the node a few µs per message instead of a callback each.

Not a security boundary by itself: a node name can be chosen by any process on the domain. With
`authenticate` (glyco_ros.message_auth: a MAC under the run's key) a message under the allowed
name is first checked: one that fails is rejected (counted in `unauthenticated`, named with its
reason) and its writer is never pinned, so a squatter up before the real node cannot take the pin.
Pinning stays the second line (SROS2 is the full answer: docs/security.md).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, Optional, Union

from rclpy.clock import Clock, ClockType
from rclpy.serialization import deserialize_message
from rclpy.waitable import NumberOfEntities, Waitable

from glyco_ros._rclpy_internals import ExcludedGroup, SerializedTaker, TakeInfo, rcl_pointer
from glyco_ros.gid_names import GidNames

UNKNOWN_NODE = "<unknown>"
DEFAULT_MAX_BYTES = 1 << 20   # per subscription: a measurement is ~1 kB, a filter status a few kB
MAX_TAKE_PER_WAKE = 256       # bounded work per wake-up: the executor (and a real sample) gets a turn
FOLD_PERIOD_S = 0.1           # dropped foreign messages reach `on_foreign` this often (steady clock)


@dataclass
class ForeignPublisher:
    """A rejected publisher: its node (as the graph named it at the time) and messages rejected."""

    node_name: str
    count: int = 0


OnMessage = Callable[[Any, TakeInfo], None]
OnForeign = Callable[[None, TakeInfo, str], None]   # msg is None: a rejected message is not deserialised
AllowedNode = Union[str, Callable[[str], bool], None]

class PinnedSubscription:
    """A subscription that accepts messages only from an allowed publisher and reports the others.

    `allowed_node`: the publishing node's fully-qualified name ('/perfusion/safety_filter') — the
    first writer under that name is then pinned by GID: a second one under the same name is foreign
    while the first is in the graph and has sent within `takeover_after_s`; it takes over once the
    first is gone or silent (a restarted node) — or a
    predicate on it; or None for trust on first use: the first message pins its publisher (by GID)
    if that publisher is then the only one on the topic; messages before that are foreign. Under
    TOFU a new writer takes over as under a name (the pinned one gone from the graph or silent for
    `takeover_after_s`), if it is then the topic's only other writer; `unpin()` trusts again at once.

    `on_message(msg, info)` and `on_foreign(None, info, node_name)` run in the node's executor (its
    Waitable and timers are in `callback_group`, default: the node's default group). A GID not (yet) in
    the graph is looked up again for up to `unknown_grace_s` (discovery can lag the first message);
    then its messages are foreign with node name '<unknown>' (under TOFU, where the identity is the
    GID, a sole writer is pinned all the same and named once the graph knows it). Use a mutually exclusive group:
    callbacks of one PinnedSubscription must not run concurrently.

    `authenticate(msg)` (optional; glyco_ros.message_auth.Verifier.check): a verdict with `.reason`
    (None: authentic) and `.accept()`; a message under the allowed name that fails it is foreign
    (counted in `unauthenticated`, named with the reason) and never pins its writer; `.accept()`
    is called only for a message that is delivered.

    `max_bytes`: the largest
    message accepted (CDR bytes); larger ones are refused before they are copied.
    Call `destroy()` before destroying the node.
    """

    def __init__(self, node, msg_type, topic: str, qos, on_message: OnMessage,
                 on_foreign: Optional[OnForeign] = None, allowed_node: AllowedNode = None, *,
                 callback_group=None, unknown_grace_s: float = 0.5,
                 takeover_after_s: float = 2.0, max_bytes: int = DEFAULT_MAX_BYTES,
                 authenticate: Optional[Callable] = None) -> None:
        self.node = node
        self.msg_type = msg_type
        self.on_message = on_message
        self.on_foreign = on_foreign
        self._allowed = allowed_node
        # authenticate(msg) -> verdict (.reason None if authentic, .accept()): message_auth.Verifier
        self._authenticate = authenticate
        self.unauthenticated = 0
        self._unknown_grace_s = unknown_grace_s
        self.accepted = 0
        self.foreign = 0
        self.foreign_publishers: dict[str, ForeignPublisher] = {}
        self.max_bytes = max_bytes
        self.oversized = 0                        # refused by size, before a copy
        self._drop: set[bytes] = set()            # GIDs foreign for good: dropped at the take
        self._dropped_by_gid: dict[bytes, list] = {}   # take -> executor: gid -> [count, info]
        self.pinned_gid: Optional[bytes] = None   # the pinned publisher (TOFU, or under the name)
        self._pinned_seen = 0.0
        self._tofu_looked = 0.0                   # TOFU: when the graph was last read for a takeover
        self._released: set[bytes] = set()        # writers known dead (release()): never pinned again
        self.takeover_after_s = takeover_after_s
        self.pinned_node: Optional[str] = None
        self.subscription = node.create_subscription(
            msg_type, topic, lambda _m: None, qos, raw=True, callback_group=ExcludedGroup())
        # GID -> node FQN from the topic's publishers; a message from a GID not named yet is held
        self.gid_names = GidNames(
            node, lambda: node.get_publishers_info_by_topic(self.subscription.topic_name),
            lambda item, name: self._dispatch(*item, name or UNKNOWN_NODE),
            callback_group=callback_group)
        self._fold_timer = node.create_timer(FOLD_PERIOD_S, self._fold_dropped,
                                             callback_group=callback_group,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME),
                                             autostart=False)
        self._waitable = _ExecutorTake(self, callback_group or node.default_callback_group)
        node.add_waitable(self._waitable)

    def _accept(self, gid: bytes, size: int) -> bool:
        """Copy this message? Not if oversized, nor from a GID that is foreign for good."""
        return size <= self.max_bytes and gid not in self._drop

    def _sort(self, data: Optional[bytes], info: TakeInfo) -> bool:
        """After a take: True = hand it to the executor (a copied message, or an oversized one to
        report); False = a foreign GID's message, counted for the next fold."""
        if data is not None or info.size > self.max_bytes:
            return True
        entry = self._dropped_by_gid.get(info.publisher_gid)
        if entry is None:
            self._dropped_by_gid[info.publisher_gid] = [1, info]
        else:
            entry[0] += 1
            entry[1] = info
        return False

    # --- in the executor --------------------------------------------------------------------

    def _fold_dropped(self) -> None:
        """The foreign messages the take dropped since the last fold: one `on_foreign` each."""
        dropped, self._dropped_by_gid = self._dropped_by_gid, {}
        for gid, (count, info) in dropped.items():
            name = self.gid_names.names.get(gid, UNKNOWN_NODE)
            for _ in range(count):
                self._reject(info, name)

    @property
    def held(self) -> int:
        """Messages that waited for the graph to name their publisher."""
        return self.gid_names.held

    def _receive(self, data: Optional[bytes], info: TakeInfo) -> None:
        gid, names = info.publisher_gid, self.gid_names
        # behind this publisher's held messages (its order kept), or not named yet: held
        name = None if names.is_held(gid) else names.resolve(gid)
        if name is None:
            names.hold(gid, (data, info), self._unknown_grace_s)
            return
        self._dispatch(data, info, name)

    def _is_allowed(self, gid: bytes, name: str) -> bool:
        if gid in self._released:
            return False
        if self._allowed is None:
            return self._trust_on_first_use(gid, name)
        if callable(self._allowed):
            return bool(self._allowed(name))
        if name != self._allowed:
            return False
        # the name is right; the writer must be the one that has held it: a second publisher under
        # the same node name (a spoofed name, or a leftover process) is foreign while the first is
        # in the graph; when it is gone (the node restarted), the new one takes over
        now = time.monotonic()
        if self.pinned_gid is None or gid == self.pinned_gid:
            self._pin(gid, name, now)
            return True
        # a SIGKILLed node stays in the graph until its DDS lease runs out (~20 s): a writer silent
        # for `takeover_after_s` yields too, so a restarted node is heard within seconds
        if now - self._pinned_seen > self.takeover_after_s or \
                all(bytes(i.endpoint_gid) != self.pinned_gid for i in self.gid_names.refresh()):
            self.node.get_logger().info(f"{self.subscription.topic_name}: {name} restarted "
                                        f"(GID {self.pinned_gid.hex()} -> {gid.hex()})")
            self._pin(gid, name, now)
            return True
        return False

    def _trust_on_first_use(self, gid: bytes, name: str) -> bool:
        """TOFU: the first sole publisher is pinned; like a named pin, a new writer takes over once
        the pinned one is gone from the graph or silent for `takeover_after_s` (a restarted
        controller has a new GID), if it is then the only other writer on the topic."""
        now = time.monotonic()
        if gid == self.pinned_gid:
            self._pinned_seen = now
            if self.pinned_node == UNKNOWN_NODE:
                self.pinned_node = name         # the graph has named it since
            return True
        stale = self.pinned_gid is not None and now - self._pinned_seen > self.takeover_after_s
        if self.pinned_gid is not None and not stale and now - self._tofu_looked < FOLD_PERIOD_S:
            return False          # a foreign flood looks at the graph at most every FOLD_PERIOD_S
        self._tofu_looked = now
        publishers = self.gid_names.refresh()
        others = [bytes(i.endpoint_gid) for i in publishers
                  if bytes(i.endpoint_gid) != self.pinned_gid and bytes(i.endpoint_gid) not in self._released]
        if self.pinned_gid is not None and not stale and len(others) < len(publishers):
            return False          # the pinned writer is in the graph and has sent lately
        if others != [gid]:
            return False          # two candidates at once: nobody is pinned
        was = self.pinned_gid
        self._pin(gid, name, now)
        self.node.get_logger().info(
            f"{self.subscription.topic_name}: pinned to the first publisher, {name} (GID {gid.hex()})"
            if was is None else f"{self.subscription.topic_name}: the pinned publisher is gone or "
            f"silent; re-pinned to the sole publisher {name} (GID {was.hex()} -> {gid.hex()})")
        return True

    def _pin(self, gid: bytes, name: str, now: float) -> None:
        self.pinned_gid, self.pinned_node, self._pinned_seen = gid, name, now

    def _dispatch(self, data: Optional[bytes], info: TakeInfo, name: str) -> None:
        if data is None:                  # refused by size: named, never deserialised
            self.oversized += 1
            self._reject(info, f"{name} (oversized message: {info.size} bytes, "
                               f"bound {self.max_bytes})")
            return
        msg = verdict = None
        if self._authenticate is not None and name != UNKNOWN_NODE and \
                (not isinstance(self._allowed, str) or name == self._allowed):
            # before pinning: a writer whose messages do not authenticate never holds the pin
            msg = deserialize_message(data, self.msg_type)
            verdict = self._authenticate(msg)
        # under TOFU the identity is the GID: a sole writer the graph has not named yet (a respawned
        # controller's first answer, discovery lagging on a loaded host) is pinned all the same
        if (verdict is None or verdict.reason is None) and \
                (name != UNKNOWN_NODE or self._allowed is None) and \
                self._is_allowed(info.publisher_gid, name):
            if verdict is not None:
                verdict.accept()
            self.accepted += 1
            self.on_message(msg if msg is not None else deserialize_message(data, self.msg_type), info)
            return
        if verdict is not None and verdict.reason is not None:
            self.unauthenticated += 1
            if info.publisher_gid != self.pinned_gid and \
                    verdict.reason.startswith(("no auth tag", "malformed", "bad MAC")):
                self._drop_for_good(info)     # a writer without the key never gets it
            name = f"{name} (unauthenticated: {verdict.reason})"
        elif name != UNKNOWN_NODE and self._foreign_for_good(name):
            self._drop_for_good(info)     # from now on dropped at the take
        if isinstance(self._allowed, str) and name == self._allowed:
            name = f"{name} (a second publisher under this node name)"
        self._reject(info, name)

    def _drop_for_good(self, info: TakeInfo) -> None:
        self._drop.add(info.publisher_gid)
        if self._fold_timer.is_canceled():
            self._fold_timer.reset()

    def _foreign_for_good(self, name: str) -> bool:
        """A node that is not the allowed one never becomes it (a second writer under the allowed
        name can take over, and under TOFU `unpin` trusts again: those stay on the full path)."""
        if isinstance(self._allowed, str):
            return name != self._allowed
        return callable(self._allowed)

    def _reject(self, info: TakeInfo, name: str) -> None:
        self.foreign += 1
        entry = self.foreign_publishers.setdefault(info.gid_hex, ForeignPublisher(name))
        entry.node_name = name if name != UNKNOWN_NODE else entry.node_name
        if entry.count == 0:
            self.node.get_logger().warning(
                f"{self.subscription.topic_name}: rejected a message from {name} "
                f"(GID {info.gid_hex}), not the pinned publisher")
        entry.count += 1
        if self.on_foreign is not None:
            self.on_foreign(None, info, name)

    # --- lifecycle --------------------------------------------------------------------------

    def unpin(self) -> None:
        """TOFU only: forget the pinned publisher; the next sole publisher's message pins again."""
        self.pinned_gid = self.pinned_node = None

    def release(self) -> None:
        """The pinned writer is known dead (its process was respawned by the supervisor): never
        accept it again, and pin the next writer at once — under the allowed name, or under TOFU
        the next sole writer besides the dead ones (a SIGKILLed writer stays listed until its DDS
        lease ends) — instead of after `takeover_after_s`."""
        if self.pinned_gid is not None:
            self._released.add(self.pinned_gid)
            self.node.get_logger().info(f"{self.subscription.topic_name}: released the pin on "
                                        f"{self.pinned_node} (GID {self.pinned_gid.hex()}): restarted")
        self.pinned_gid = self.pinned_node = None

    def destroy(self) -> None:
        """Destroy the waitable, the subscription and the timers."""
        for destroy, entity in ((self.node.remove_waitable, self._waitable),
                                (self.node.destroy_subscription, self.subscription),
                                (self.node.destroy_timer, self.gid_names.timer),
                                (self.node.destroy_timer, self._fold_timer)):
            if entity is None:
                continue
            try:
                destroy(entity)
            except Exception:   # noqa: BLE001 — the node is already gone
                pass


class _ExecutorTake(Waitable):
    """The executor waits on the subscription itself (through this waitable, while the
    subscription's own group keeps the executor from taking it) and takes what is ready
    (at most MAX_TAKE_PER_WAKE) with their GIDs. No second thread and no hand-over."""

    def __init__(self, pinned: PinnedSubscription, callback_group) -> None:
        super().__init__(callback_group)
        self._pinned = pinned
        self._sub = pinned.subscription
        self._taker = SerializedTaker()
        self._index: Optional[int] = None
        self._entered = False

    def __enter__(self):   # the executor holds every waitable while it waits on them
        self._entered = False
        self._sub.handle.__enter__()   # InvalidHandle once destroyed: the executor skips us
        self._entered = True

    def __exit__(self, *exc):
        if self._entered:
            self._entered = False
            self._sub.handle.__exit__(*exc)

    def get_num_entities(self) -> NumberOfEntities:
        return NumberOfEntities(num_subs=1)

    def add_to_wait_set(self, wait_set) -> None:
        # rclpy calls this even for a waitable whose __enter__ failed (not counted in the set)
        self._index = wait_set.add_subscription(self._sub.handle) if self._entered else None

    def is_ready(self, wait_set) -> bool:
        return self._index is not None and wait_set.is_ready("subscription", self._index)

    def take_data(self):
        pinned, out = self._pinned, []
        with self._sub.handle:
            pointer, topic = rcl_pointer(self._sub), self._sub.topic_name
            for _ in range(MAX_TAKE_PER_WAKE):
                taken = self._taker.take_locked(pointer, topic, pinned._accept)
                if taken is None:
                    break
                if pinned._sort(*taken):
                    out.append(taken)
        return out

    async def execute(self, taken) -> None:
        for data, info in taken or ():
            self._pinned._receive(data, info)
        self._pinned._fold_dropped()


def peer_name(node, name: str) -> str:
    """A peer node's fully-qualified name: `name` as is if absolute, else in `node`'s namespace."""
    if name.startswith("/"):
        return name
    return f"{node.get_namespace().rstrip('/')}/{name}"


class ForeignSenders:
    """What one node has rejected from foreign publishers, across its pinned subscriptions: the
    `on_foreign` callback they share, a count per sender, and the diagnostics value that lists them
    (node name, GID, count) so the event is on /diagnostics and in the bag."""

    def __init__(self, node) -> None:
        self._node = node
        self.by_gid: dict[str, dict] = {}
        self.last = ""

    def __call__(self, msg, info: TakeInfo, node_name: str) -> None:   # noqa: ARG002
        entry = self.by_gid.setdefault(info.gid_hex, {"node": node_name, "count": 0})
        entry["count"] += 1
        self.last = f"rejected a message from foreign node {node_name} (gid {info.gid_hex})"

    @property
    def total(self) -> int:
        return sum(e["count"] for e in self.by_gid.values())

    def describe(self) -> str:
        return "; ".join(f"{e['node']} gid {gid} x{e['count']}" for gid, e in self.by_gid.items())
