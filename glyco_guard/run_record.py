"""The supervisor's typed record of a run: what it heard, per sample and per node, while the graph ran
(summarised into summary.json by run_summary)."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

from glyco_ros.status_msg import AdaptorStatus, FilterStatus


@dataclass
class RunRecord:
    measurement: dict[int, dict] = field(default_factory=dict)       # sample -> decoded measurement
    latest_sample: int = -1                                          # max(measurement): kept, not searched
    filter: dict[int, FilterStatus] = field(default_factory=dict)    # sample -> the filter's answer
    filter_wall: dict[int, float] = field(default_factory=dict)      # sample -> steady arrival time
    # earlier, different answers to a sample (a restarted filter answering it again): the input
    # check (record_check) accepts any answer the filter gave for the sample, not only the last
    filter_earlier: dict[int, list[FilterStatus]] = field(default_factory=dict)
    adaptor: dict[int, AdaptorStatus] = field(default_factory=dict)  # sample -> the adaptor's state
    max_windows: int = 0                                             # max(adaptor windows): kept, not searched
    diagnostics: dict[str, dict] = field(default_factory=dict)       # status name -> last values
    diagnostics_at: dict[str, float] = field(default_factory=dict)   # node -> steady time last heard
    events: list[dict] = field(default_factory=list)                 # scenario events applied
    errors: list[dict] = field(default_factory=list)                 # error() entries
    ticks: int = 0
    ticks_without_adaptor: int = 0
    foreign: dict[str, str] = field(default_factory=dict)            # publisher GID -> node name
    type_conflicts: list[str] = field(default_factory=list)          # foreign-typed endpoints, named
    rejected: list[str] = field(default_factory=list)                # unusable status records
    unauthenticated: int = 0                                         # messages that failed the MAC check
    restarts: dict[str, int] = field(default_factory=dict)           # node -> respawns
    bags: list[str] = field(default_factory=list)
    live_view: dict | None = None                                    # its stats, if --live

    def filter_answers(self) -> dict[int, list[FilterStatus]]:
        """sample -> every answer the filter recorded for it (the last one last)."""
        return {k: self.filter_earlier.get(k, []) + [st] for k, st in self.filter.items()}


def error(node: str, sample, reason: str) -> dict:
    """One entry of summary.json's `errors`."""
    return {"node": node, "sample": sample, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "reason": reason}
