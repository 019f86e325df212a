"""Where the live view reads the graph's messages: one interface, two sources.

`bag` (bag_source.py): the bag the audit recorder on this host is writing, no DDS participant at all.
`dds` (dds_source.py): DDS readers, made on demand (sampled) or for every message (`--live-rate 0`).
A source runs in the view's thread (`run`, until the server's stop is set, then one last read) and
is told of each channel the server advertises (`advertised`).
"""
from __future__ import annotations

from glyco_ros import graph_topics

GLOBAL_TOPICS = ("/diagnostics", "/parameter_events")
DERIVED = "/glyco_guard/live"
# the JSON channel made from each source topic (relative to the namespace): a client watching the
# JSON channel needs the source's reader too
DERIVED_FROM = {"safety_filter/status": "filter", "margin_adaptor/status": "adaptor", "q_glc": "limits"}
SHARED_DEPTH = 10         # /diagnostics, /parameter_events in sampled mode: several writers, low rate
# subscribed before the graph starts (a lockstep run can be over in less than one discovery
# period); anything else in the namespace is picked up by discovery
CORE_TOPICS = {**graph_topics.NAMESPACED,      # the graph's one table (types declared, not discovered)
               **{t: ty for t, ty in graph_topics.GLOBAL.items() if t != "/clock"}}


class Source:
    """What LiveViewServer asks of where it reads (`view`: the server, its channel book and demand)."""

    name = ""

    def __init__(self, view) -> None:
        self.view = view

    def run(self) -> None:
        """The view's thread: advertise the core topics, `view.started()`, read until
        `view._stop` is set, then read once more (a viewer ends on the run's last state)."""
        raise NotImplementedError

    def advertised(self, topic: str, msgtype: str, channel, qos) -> None:
        """The server advertised `topic` (a foxglove channel): read it from now on, or on demand."""
        raise NotImplementedError

    def stats(self) -> dict:
        """This source's part of the view's stats (bag_bytes_read, readers_made, readers_at_end)."""
        return {}
