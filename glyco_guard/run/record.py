"""The supervisor's typed record of a run: what it heard, per sample and per node, while the graph ran
(summarised into summary.json by summary.py).

Bounded: per-sample data goes to the streamed `samples` file (sample_log.py) as it arrives; in
memory stay only the newest samples' typed statuses the live loop looks up (`recent_*`, without
the record's raw `values`), the newest sample indices (to tell a latched repeat), running maxima,
and per-node state (diagnostics by status name, errors, restarts).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

from glyco_guard.run import sample_log
from glyco_guard.run.record_check import sent_plan
from glyco_guard.run.sample_log import MEASUREMENT_KEYS, SampleLog, Samples
from glyco_ros.status_msg import AdaptorStatus, FilterStatus

RECENT = 1000        # samples told from a repeat: the supervisor's reader depth (a latched replay)
RECENT_STATUSES = 32  # statuses kept for the live loop (progress line, the last sample's settle)
AHEAD = 100          # a measurement this far past the newest is one the plant cannot have reached
REJECTED_KEPT = 20   # unusable records kept verbatim for summary.json (the rest only counted)


class Recent(dict):
    """sample -> value for about the newest `keep` samples (pruned in batches: amortised O(1))."""

    def __init__(self, keep: int = RECENT):
        super().__init__()
        self.keep = keep

    def put(self, k: int, value) -> None:
        self[k] = value
        if len(self) > 2 * self.keep:
            newest = max(self)
            for j in [j for j in self if j <= newest - self.keep]:
                del self[j]

    def newest(self):
        return self[max(self)] if self else None


@dataclass
class RunRecord:
    samples: SampleLog | None = None                                 # per-sample lines (None: not kept)
    latest_sample: int = -1                                          # max accepted measurement
    measured: Recent = field(default_factory=Recent)                 # newest samples measured (repeats)
    measurements: int = 0                                            # accepted measurements
    recent_filter: Recent = field(default_factory=lambda: Recent(RECENT_STATUSES))   # sample -> answer
    recent_adaptor: Recent = field(default_factory=lambda: Recent(RECENT_STATUSES))  # sample -> state
    last_adaptor: AdaptorStatus | None = None                        # the newest sample's
    max_windows: int = 0                                             # max(adaptor windows)
    diagnostics: dict[str, dict] = field(default_factory=dict)       # status name -> last values
    diagnostics_at: dict[str, float] = field(default_factory=dict)   # node -> steady time last heard
    events: list[dict] = field(default_factory=list)                 # scenario events applied
    errors: list[dict] = field(default_factory=list)                 # error() entries
    ticks: int = 0
    ticks_without_adaptor: int = 0
    foreign: dict[str, str] = field(default_factory=dict)            # publisher GID -> node name
    type_conflicts: list[str] = field(default_factory=list)          # foreign-typed endpoints, named
    rejected: list[str] = field(default_factory=list)                # the first unusable records
    rejected_count: int = 0
    unauthenticated: int = 0                                         # messages that failed the MAC check
    restarts: dict[str, int] = field(default_factory=dict)           # node -> respawns
    bags: list[str] = field(default_factory=list)
    live_view: dict | None = None                                    # its stats, if --live
    _read: Samples | None = field(default=None, repr=False)          # read_samples(), once

    def reject(self, what: str) -> None:
        self.rejected_count += 1
        if len(self.rejected) < REJECTED_KEPT:
            self.rejected.append(what)

    def add_measurement(self, m: dict) -> bool:
        """Record a decoded measurement; False for a latched repeat or an impossible index."""
        k = m["sample"]
        if self.latest_sample >= 0 and (k in self.measured or k > self.latest_sample + AHEAD
                                        or k <= self.latest_sample - RECENT):
            return False        # older than RECENT: not told from a repeat, and long stepped past
        self.measured.put(k, True)
        self.measurements += 1
        self.latest_sample = max(self.latest_sample, k)
        self._write("measurement", k, {key: m[key] for key in MEASUREMENT_KEYS})
        return True

    def add_filter(self, st: FilterStatus, wall: float) -> None:
        self.recent_filter.put(st.sample, replace(st, values={}))     # the typed fields only
        self._write("filter", st.sample, {
            "u_d": st.u_d, "u_applied": st.u_applied, "theta": st.theta, "modified": st.modified,
            "certified": st.certified, "fallback": st.fallback, "wall": wall,
            # the answer used was sent before this measurement (an unstamped controller's stale one)
            "early": st.values.get("answer_arrived_before_measurement") == "True",
            "plan": sent_plan(st)})          # what record_check compares a plan input with

    def add_adaptor(self, st: AdaptorStatus) -> None:
        st = replace(st, values={})
        self.recent_adaptor.put(st.sample, st)
        if self.last_adaptor is None or st.sample >= self.last_adaptor.sample:
            self.last_adaptor = st
        self.max_windows = max(self.max_windows, st.windows)
        self._write("adaptor", st.sample, {
            "phase": st.phase, "theta": st.theta, "windows": st.windows, "alarms": st.alarms,
            "iterations": st.iterations, "J_star": st.J_star, "J_monitor": st.J_monitor})

    def _write(self, kind: str, k: int, values: dict) -> None:
        if self.samples is not None:
            self.samples.write(kind, k, values)

    def read_samples(self) -> Samples:
        """Everything recorded per sample, as columns: the file read once, when the run is over."""
        if self._read is None:
            if self.samples is None:
                self._read = sample_log.from_rows(lambda: ())
            else:
                self.samples.flush_held()
                self._read = self.samples.read()
        return self._read

    def input_record(self) -> tuple[dict[int, dict], dict[int, list]]:
        """What record_check compares, read back from the streamed record: sample -> the plant's
        measurement (u_applied, input_source of the sample before) and sample -> every answer the
        filter gave for it (a restarted filter may answer a sample twice), with the plan it sent."""
        if self.samples is None:
            return {}, {}
        self.samples.flush_held()
        return sample_log.input_record(self.samples.path, self.samples.held or ())

def error(node: str, sample, reason: str) -> dict:
    """One entry of summary.json's `errors`."""
    return {"node": node, "sample": sample, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "reason": reason}
