"""Foreign-typed endpoints on the graph's own topics, named at once (issue #24 item 3).

A stray node publishing `u_applied` as std_msgs/Float64 cannot be matched by the graph's readers
(DDS matches by type), so it cannot move the plant; what it can do is confuse a reader that
subscribes by the first type it discovers, and hide. `glyco-guard run` therefore looks at its own
topics (glyco_ros.graph_topics) from the start and all through the run: each conflict is printed the
first time it is seen, kept for summary.json (`type_conflicts`, and a warning) and named in the
recorder's diagnostics and bag metadata by the recorder itself.
"""
from __future__ import annotations

import sys
import time

from glyco_ros.graph_topics import conflicts, topic_types


class TypeConflictWatch:
    def __init__(self, node, namespace: str, found: list[str], period_s: float = 2.0,
                 u_desired_type: str | None = None) -> None:
        self.node, self.found, self.period_s = node, found, period_s
        self.types = topic_types(namespace, u_desired_type)
        self._at = 0.0
        self._printed: set[str] = set()

    def poll(self, force: bool = False) -> list[str]:
        """Look now if `period_s` has passed (or `force`); returns the conflicts new this time."""
        now = time.monotonic()
        if not force and now - self._at < self.period_s:
            return []
        self._at = now
        new = []
        for topic, declared in self.types.items():
            for line in conflicts(topic, declared, self.node.get_publishers_info_by_topic(topic),
                                  self.node.get_subscriptions_info_by_topic(topic)):
                if line not in self.found:
                    self.found.append(line)
                    new.append(line)
        self.announce(new)
        return new

    def announce(self, lines: list[str]) -> None:
        """Print each conflict once, whoever saw it: the recorder may discover an intruder the
        supervisor's own look missed (a loaded host, a short run), and the console must name it too."""
        for line in lines:
            if line not in self._printed:
                self._printed.add(line)
                print(f"glyco-guard run: WARNING: type conflict: {line}; not the graph's "
                      "endpoint: left out of readiness, not read or recorded as the graph's",
                      file=sys.stderr, flush=True)
