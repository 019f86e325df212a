"""The plant's input gate: which input the plant applies at sample k, and why (plain Python).

The plant applies an input only if it is the safety filter's answer to the *current* sample: it
comes from the filter's own publisher (`trusted`, decided by the node from the publisher's GID),
names sample k, is finite in [0, 1], and is the first such answer for k (applied once). Anything else
is rejected with a reason the node counts and reports. When no certified input for k is in when the
plant must step (its deadline in lockstep, its timer in real time), the gate returns the documented
conservative fallback instead — never an unbounded hold:

- `plan` (default): the next element of the last certified plan the filter sent with an input
  (certified by the filter at that sample, under its nominal model), while the plan lasts; then
  `safe_input`;
- `hold`: the last applied input for at most `hold_max_samples` consecutive samples, then
  `safe_input`;
- `safe`: `safe_input` at once (u = 1, all low-glucose medium, is the input that lowers q_glc most).

Sample indices, not message counts, decide everything: a late answer (for a sample already stepped)
is rejected as late, so after any single late, missing, duplicate or foreign message the plant is
back on certified inputs at the next sample the filter answers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from glyco_ros.param_table import CORE, Param, check
from perfusion_model.operating_point import U_NOMINAL

ACCEPTED = "accepted"
FOREIGN = "foreign"          # not the filter's publisher
INVALID = "invalid"          # non-finite or out-of-range input, or a malformed sample index
LATE = "late"                # answers a sample the plant has already stepped
AHEAD = "ahead"              # names a sample the plant has not published yet
DUPLICATE = "duplicate"      # a second answer for the current sample
NOT_WAITING = "not_waiting"  # the plant is not waiting for an input (not started, or done)
REJECTIONS = (FOREIGN, INVALID, LATE, AHEAD, DUPLICATE, NOT_WAITING)

POLICIES = ("plan", "hold", "safe")
# the policy's node parameters, each range written once: FallbackPolicy checks them, the plant node
# declares them (perfusion_sim/params.py), the config check reads them; defaults: FallbackPolicy's
FALLBACK_PARAMS = {
    "missed_step_policy": Param("str", CORE, choices=POLICIES,
                                description="no certified input in time: plan (the filter's last "
                                            "certified plan, then safe_input), hold (last input, at "
                                            "most hold_max_samples, then safe_input) or safe"),
    "hold_max_samples": Param("int", CORE, 0, 288,
                              description="hold policy: consecutive samples held before safe_input"),
    "safe_input": Param("float", CORE, 0.0, 1.0,
                        description="the conservative input (u = 1 lowers q_glc most)"),
}


@dataclass(frozen=True)
class FallbackPolicy:
    """What the plant applies when no certified input for the current sample is in time."""

    policy: str = "plan"
    hold_max_samples: int = 3
    safe_input: float = 1.0

    def __post_init__(self):
        for name, field_name in (("missed_step_policy", "policy"), ("hold_max_samples", "hold_max_samples"),
                                 ("safe_input", "safe_input")):
            check(FALLBACK_PARAMS[name], getattr(self, field_name), name, ros_typed=False)


@dataclass(frozen=True)
class Applied:
    """The input the plant applies at `sample` and where it came from."""

    sample: int
    u: float
    source: str          # "certified" | "plan" | "hold" | "safe"
    fallback_samples: int   # consecutive samples without a certified input, this one included

    @property
    def certified(self) -> bool:
        """True for the filter's answer to this sample and for an element of a certified plan."""
        return self.source in ("certified", "plan")


def _valid_input(u) -> bool:
    return isinstance(u, (int, float)) and not isinstance(u, bool) and math.isfinite(u) \
        and 0.0 <= u <= 1.0


@dataclass
class PlantInputGate:
    """One per plant. `open(k)` when measurement k is published, `offer(...)` per input message,
    `decide()` when the plant steps."""

    policy: FallbackPolicy = field(default_factory=FallbackPolicy)
    u_initial: float = U_NOMINAL

    def __post_init__(self):
        self.sample: int | None = None        # the sample the plant waits an input for
        self.accepted: float | None = None
        self._plan: list[float] = []           # certified inputs for samples plan_from, +1, ...
        self._plan_from = 0
        self.last_applied = float(self.u_initial)
        self.fallback_run = 0                  # consecutive samples decided without an input
        self.counts = {r: 0 for r in REJECTIONS}
        self.counts.update(accepted=0, certified=0, plan=0, hold=0, safe=0)

    # ------------------------------------------------------------------ inputs
    def open(self, sample: int) -> None:
        """The plant has published measurement `sample` and now waits for its input."""
        self.sample, self.accepted = int(sample), None

    def close(self) -> None:
        """The plant stopped waiting (done): every later input is rejected as not waited for."""
        self.sample, self.accepted = None, None

    def offer(self, sample, u, plan=(), trusted: bool = True) -> str:
        """Judge one input message; returns ACCEPTED or the reason it was rejected (counted)."""
        verdict = self._judge(sample, u, plan, trusted)
        self.counts[verdict] += 1
        if verdict == ACCEPTED:
            self.accepted = float(u)
            good = [float(v) for v in plan] if all(_valid_input(v) for v in plan) else []
            self._plan, self._plan_from = good, self.sample + 1
        return verdict

    def _judge(self, sample, u, plan, trusted: bool) -> str:
        if not trusted:
            return FOREIGN
        if not isinstance(sample, (int, float)) or isinstance(sample, bool) or \
                not math.isfinite(sample) or sample != int(sample) or not _valid_input(u):
            return INVALID
        if self.sample is None:
            return NOT_WAITING
        sample = int(sample)
        if sample < self.sample:
            return LATE
        if sample > self.sample:
            return AHEAD
        if self.accepted is not None:
            return DUPLICATE
        return ACCEPTED

    @property
    def has_input(self) -> bool:
        return self.accepted is not None

    # ------------------------------------------------------------------ stepping
    def decide(self) -> Applied:
        """The input for the current sample: the accepted one, else the fallback. Closes the sample."""
        k = -1 if self.sample is None else self.sample
        if self.accepted is not None:
            u, source, self.fallback_run = self.accepted, "certified", 0
        else:
            self.fallback_run += 1
            u, source = self._fallback(k)
        self.counts[source] += 1
        self.last_applied = u
        self.sample, self.accepted = None, None
        return Applied(k, u, source, self.fallback_run)

    def _fallback(self, k: int) -> tuple[float, str]:
        p = self.policy
        if p.policy == "plan":
            i = k - self._plan_from
            if 0 <= i < len(self._plan):
                return self._plan[i], "plan"
        elif p.policy == "hold" and self.fallback_run <= p.hold_max_samples:
            return self.last_applied, "hold"
        return float(p.safe_input), "safe"


def gate_defaults() -> dict:
    """The CORE defaults of FALLBACK_PARAMS (a plant node's table: perfusion_sim, plant_gateway)."""
    fb = FallbackPolicy()
    return {"missed_step_policy": fb.policy, "hold_max_samples": fb.hold_max_samples,
            "safe_input": fb.safe_input}
