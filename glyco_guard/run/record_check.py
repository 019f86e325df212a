"""The plant's inputs checked, not believed: what the plant says it applied at each sample against
what the filter certified for that sample (plain Python; issue #24 item 2).

The plant's measurement k+1 carries the input it applied at sample k and its source
(glyco_ros/measurement_msg.py: certified = the filter's answer to k, plan = an element of the last
certified plan it accepted, hold, safe). The filter's status for sample k is its audit record: the
input it answered with (`u_applied`) and the plan it sent with it (`planned[fallback_step + 1:]`,
as its node builds the u_applied message). Per sample:

- certified: the filter answered k, and with exactly this input;
- plan: the plant's last certified sample j < k exists, the filter answered j, and the input is
  element k - j - 1 of the plan it sent with that answer;
- safe: the input is the plant's `safe_input` (when known);
- hold: the input is the one applied at k - 1 (documented, bounded, but certified by no one).

Any other case (a value the filter never certified for that sample, no answer for a sample the plant
calls certified, an unknown source, a sample with no plant record) is a mismatch naming the sample.
One exception, named apart: a sample with no plant record whose next measurement the plant's stand-in
(the OPC UA gateway) itself named as stepped by the DCS during a link outage (`outage`): it was not
under supervision, so the run is degraded, not failed; the simulator plant names none, so a sample
it skips still fails. Likewise a measurement the gateway names as carrying no usable report of the
input before it (`unreported`: the DCS's u_applied/input_source rejected) and that claims nothing
(u_applied non-finite). The samples the record does hold are checked all the same.
`plant_inputs` counts only what passed its check; the rest is `unverified`. Used by summary.py (the
supervisor's record) and audit.check_summary_against_bag (the same check on the bag's messages).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

SOURCES = ("certified", "plan", "hold", "safe")   # glyco_ros.measurement_msg.INPUT_SOURCES
TOLERANCE = 1e-12       # both sides carry the same float64 (JointState position, repr in the status)


def sent_plan(status) -> list[float]:
    """The plan the filter sent with its answer (what the plant's gate keeps): [] if none/unreadable.
    `status`: a FilterStatus (its record's `planned`, `fallback_step`) or a sample_log.Answer."""
    if hasattr(status, "plan"):
        return list(status.plan)
    values = getattr(status, "values", {}) or {}
    try:
        planned = json.loads(values.get("planned", "[]"))
        step = int(float(values.get("fallback_step", "-1")))
        return [float(v) for v in planned[step + 1:]] if step >= 0 else []
    except (ValueError, TypeError):
        return []


def _answers(answers: dict, k) -> list:
    """Every answer the filter recorded for sample k (a restarted filter may answer k twice)."""
    v = answers.get(k)
    return [] if v is None else list(v) if isinstance(v, (list, tuple)) else [v]


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def _same(a: float, b: float) -> bool:
    return math.isfinite(a) and math.isfinite(b) and abs(a - b) <= TOLERANCE


@dataclass
class InputCheck:
    samples: list[int] = field(default_factory=list)                 # the samples the plant stepped
    verified: dict[int, str] = field(default_factory=dict)           # sample -> source (checked)
    mismatches: dict[int, str] = field(default_factory=dict)         # sample -> why it failed
    missing: list[int] = field(default_factory=list)                 # stepped, but no plant record
    source_of: dict[int, str] = field(default_factory=dict)          # sample -> the plant's claim
    unsupervised: list[int] = field(default_factory=list)            # no record: a named outage
    unreported: list[int] = field(default_factory=list)              # named: the report unusable

    @property
    def ok(self) -> bool:
        return not self.mismatches and not self.missing

    @property
    def plant_inputs(self) -> dict[str, int]:
        counts = {s: 0 for s in SOURCES}
        for src in self.verified.values():
            counts[src] += 1
        counts["unverified"] = len(self.mismatches)
        return counts

    @property
    def uncertified_applied(self) -> int:
        """Inputs no one certified for their sample: holds, and every mismatch."""
        return self.plant_inputs["hold"] + len(self.mismatches)

    @property
    def fallbacks(self) -> int:
        """Samples the plant stepped without the filter's answer to them (its own account)."""
        return sum(1 for k in self.samples if self.source_of.get(k) != "certified")

    def errors(self, limit: int = 10) -> list[str]:
        """One line per failed sample (the first `limit`), then how many more."""
        lines = [f"sample {k}: {why}" for k, why in sorted(self.mismatches.items())[:limit]]
        if len(self.mismatches) > limit:
            lines.append(f"... and {len(self.mismatches) - limit} more sample(s): "
                         f"{sorted(self.mismatches)[limit:limit + 20]}")
        if self.missing:
            lines.append(f"no plant record (measurement) for stepped sample(s) {self.missing[:20]}")
        return lines

    def as_summary(self) -> dict:
        return {"ok": self.ok, "samples_checked": len(self.samples),
                "mismatched_samples": sorted(self.mismatches)[:100],
                "missing_plant_record": self.missing[:100],
                "outage_unrecorded": self.unsupervised[:100],
                "input_unreported": self.unreported[:100], "errors": self.errors()}


def check_inputs(measurement: dict[int, dict], answers: dict, safe_input: float | None = None,
                 outage: set[int] | frozenset = frozenset(),
                 unreported: set[int] | frozenset = frozenset()) -> InputCheck:
    """`measurement`: sample -> decoded measurement (its `u_applied` and `input_source` are those of
    the sample before); `answers`: sample -> the filter's status record(s) for it (`.u_applied`, `.values`; one, or
    a list when it answered twice).
    `outage`: the samples the plant's stand-in names as stepped without the graph (a link outage);
    `unreported`: the measurements it names as carrying no usable report of the input before them.
    Checks every sample k with measurement k+1 (the plant stepped k), and names the holes between."""
    out = InputCheck()
    if not measurement:
        return out
    first, last = min(measurement), max(measurement)
    holes = [k for k in range(first, last) if k + 1 not in measurement]
    out.unsupervised = [k for k in holes if k + 1 in outage]
    out.missing = [k for k in holes if k + 1 not in outage]
    out.unreported = [k for k in range(first, last) if k + 1 in unreported and k + 1 in measurement
                      and not _finite(measurement[k + 1]["u_applied"])]
    out.samples = [k for k in range(first, last) if k + 1 in measurement and k not in out.unreported]
    last_certified = None          # the plant's last sample on the filter's answer (its gate's plan)
    for k in out.samples:
        after = measurement[k + 1]
        u = float(after["u_applied"])
        index = after["input_source"]
        src = SOURCES[int(index)] if math.isfinite(index) and 0 <= index < len(SOURCES) \
            and index == int(index) else None
        out.source_of[k] = src or "?"
        why = None
        if src is None:
            why = f"the plant reports an unknown input source {index!r} (applied u = {u!r})"
        elif src == "certified":
            sent = [float(st.u_applied) for st in _answers(answers, k)]
            if not sent:
                why = (f"the plant applied u = {u!r} as the filter's answer, but the filter "
                       "recorded no answer for this sample")
            elif not any(_same(u, v) for v in sent):
                why = (f"the plant applied u = {u!r} as the filter's answer; the filter certified "
                       f"u = {' or '.join(repr(v) for v in sent)} for this sample")
            last_certified = k
        elif src == "plan":
            j = last_certified
            plans = [sent_plan(st) for st in _answers(answers, j)] if j is not None else []
            i = k - j - 1 if j is not None else -1
            if j is None:
                why = f"the plant applied u = {u!r} from a certified plan, but it accepted no answer before"
            elif not plans:
                why = (f"the plant applied u = {u!r} from the plan of sample {j}, for which the filter "
                       "recorded no answer")
            elif not any(0 <= i < len(p) and _same(u, p[i]) for p in plans):
                held = [p[i] if 0 <= i < len(p) else "no such element" for p in plans]
                why = (f"the plant applied u = {u!r} as element {i + 1} of the plan the filter sent at "
                       f"sample {j}, which holds {' or '.join(map(str, held))}")
        elif src == "safe":
            if safe_input is not None and not _same(u, float(safe_input)):
                why = f"the plant applied u = {u!r} as its safe input, which is {safe_input!r}"
        elif src == "hold":
            before = measurement.get(k)
            if before is not None and before["input_source"] >= 0 and \
                    not _same(u, float(before["u_applied"])):
                why = (f"the plant applied u = {u!r} as a hold of the last input, which was "
                       f"{before['u_applied']!r}")
        if why is None:
            out.verified[k] = src
        else:
            out.mismatches[k] = why
    return out


def outage_samples(ranges: str) -> list[int]:
    """The samples of a gateway's diagnostics list ("11-16,40-45" or "10,11"); [] if none."""
    out = []
    for part in (ranges or "").split(","):
        a, sep, b = part.strip().partition("-")
        if a.isdigit() and (b if sep else a).isdigit():
            out.extend(range(int(a), int(b if sep else a) + 1))
    return out


def safe_input_of(gen: dict) -> float:
    """The plant's safe_input in this run (its params file, else the gate's default)."""
    from glyco_ros.input_gate import FallbackPolicy
    block = gen.get("file", {}).get("/**/perfusion_sim", {}).get("ros__parameters", {})
    return float(block.get("safe_input", FallbackPolicy().safe_input))
