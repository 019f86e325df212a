"""GID -> node name from the ROS graph, for one listing of endpoints; never waits in an executor.

Why one resolver: a pinned subscription names the publisher of each message, the caller-aware
executor the client of each service request (caller_identity.py), both from the graph, where a node
name (from ros_discovery_info) can trail the endpoint's first message by a few hundred ms on a
loaded host. Neither may sleep for it inside the executor: an item whose GID is not named yet is
`hold()`-en, in order per GID, and a steady timer looks again every `poll_s` until it is named or
its deadline passes; then `release(item, name or None)` runs, in the executor.
"""
from __future__ import annotations

import time
from collections import deque
from typing import Any, Callable, Iterable, Optional

from rclpy.clock import Clock, ClockType

UNKNOWN_NAME = "_NODE_NAME_UNKNOWN_"            # rmw_dds_common's placeholders for an endpoint
UNKNOWN_NAMESPACE = "_NODE_NAMESPACE_UNKNOWN_"  # whose node is not known (yet)
MAX_CACHED = 1024


def fqn(info) -> str:
    """An endpoint info's node as a fully qualified name."""
    return f"{info.node_namespace.rstrip('/')}/{info.node_name}"


class GidNames:
    """`listing()` -> the endpoint infos to name GIDs from (e.g. a topic's publishers); cached.
    `release(item, name)` gets each held item once, `name` None if its deadline passed unnamed."""

    def __init__(self, node, listing: Callable[[], Iterable[Any]],
                 release: Callable[[Any, Optional[str]], None], *, poll_s: float = 0.05,
                 callback_group=None) -> None:
        self._listing, self._release = listing, release
        self.names: dict[bytes, str] = {}
        self._held: dict[bytes, deque] = {}          # unnamed GID -> its items, in order
        self._deadline: dict[bytes, float] = {}      # unnamed GID -> monotonic give-up time
        self.held = 0                                # items that waited for the graph
        self.timer = node.create_timer(poll_s, self._retry, callback_group=callback_group,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME),
                                       autostart=False)

    def refresh(self) -> list:
        """Re-read the listing; cache every GID whose node is known. Returns the infos."""
        infos = list(self._listing())
        if len(self.names) >= MAX_CACHED:
            self.names.clear()
        for i in infos:
            # Fast DDS lists an endpoint as soon as DDS discovers it, with placeholder names until
            # the node's ros_discovery_info arrives: not named yet
            if i.node_name != UNKNOWN_NAME and i.node_namespace != UNKNOWN_NAMESPACE:
                self.names[bytes(i.endpoint_gid)] = fqn(i)
        return infos

    def resolve(self, gid: bytes) -> Optional[str]:
        """The cached name, else one look at the graph; None: not named (yet)."""
        name = self.names.get(gid)
        if name is None:
            self.refresh()
            name = self.names.get(gid)
        return name

    def is_held(self, gid: bytes) -> bool:
        return gid in self._held

    def hold(self, gid: bytes, item, grace_s: float) -> None:
        """Keep `item` until `gid` is named or `grace_s` after its GID's first held item."""
        self.held += 1
        if gid in self._held:
            self._held[gid].append(item)
            return
        self._held[gid] = deque([item])
        self._deadline[gid] = time.monotonic() + grace_s
        if self.timer.is_canceled():
            self.timer.reset()

    def _retry(self) -> None:
        now = time.monotonic()
        self.refresh()
        for gid in list(self._held):
            name = self.names.get(gid)
            if name is None and now < self._deadline[gid]:
                continue
            items = self._held.pop(gid)
            del self._deadline[gid]
            for item in items:
                self._release(item, name)
        if not self._held:
            self.timer.cancel()
