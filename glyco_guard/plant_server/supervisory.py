"""The supervisory-control contract of the virtual DCS, plain Python (no OPC UA): which input the
plant gets each sample, when the DCS sheds to its local law and when it returns to remote.

A DCS that takes setpoints from a supervisory layer must not trust that layer to stay alive: if the
heartbeat stops changing for `heartbeat_timeout_s`, the DCS goes LOCAL and runs its own law (the P
law of controller_node, or a fixed safe input); it goes back to REMOTE only after
`remote_after_good_writes` consecutive good setpoint writes with a live heartbeat, so one stray write
from a half-recovered client does not take control back. A refused write (out of range, non-finite,
access denied) never changes the setpoint and restarts the count. Time is the caller's monotonic
clock in seconds, so tests drive it directly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from controller_node.p_controller import PController, PControllerConfig

REMOTE, LOCAL = "REMOTE", "LOCAL"
OK, OUT_OF_RANGE, NON_FINITE, DENIED = "ok", "out_of_range", "non_finite", "access_denied"


@dataclass(frozen=True)
class Decision:
    """What the plant gets over the next sample."""

    u: float
    source: str                  # "remote" | "local"
    setpoint_sample: int | None  # remote: the sample the setpoint was written for


class Supervisory:
    """Mode, setpoint and heartbeat of the DCS (see the module docstring)."""

    def __init__(self, *, heartbeat_timeout_s: float, remote_after_good_writes: int, local_law: str,
                 local_safe_input: float, u_initial: float, now: float,
                 controller: PControllerConfig | None = None):
        self.timeout = float(heartbeat_timeout_s)
        self.needed = int(remote_after_good_writes)
        self.local_law = local_law
        self.safe_input = float(local_safe_input)
        # the DCS's own law explores nothing: a plant's fallback is deterministic
        cfg = controller or PControllerConfig()
        self.p_law = PController(PControllerConfig(u0=cfg.u0, p_g0_opt=cfg.p_g0_opt,
                                                   gain_per_point=cfg.gain_per_point, exploration=0.0))
        self.mode, self.reason = REMOTE, "remote: supervisory setpoints (start)"
        self.setpoint, self.setpoint_sample = float(u_initial), None
        self.heartbeat, self.heartbeat_changed = None, now
        self.good_writes = 0
        self.local_samples = 0
        self.counts = {"setpoints": 0, OUT_OF_RANGE: 0, NON_FINITE: 0, DENIED: 0, "sheds": 0,
                       "returns": 0}

    def start(self, now: float) -> None:
        """Service starts (sample 0 is out): the heartbeat timeout counts from here."""
        self.heartbeat_changed = now

    # ------------------------------------------------------------------ writes
    def on_heartbeat(self, value: int, now: float) -> None:
        if value != self.heartbeat:
            self.heartbeat, self.heartbeat_changed = value, now

    def heartbeat_alive(self, now: float) -> bool:
        return now - self.heartbeat_changed <= self.timeout

    @staticmethod
    def judge(u, lo: float, hi: float, denied: bool = False) -> str:
        """OK or why a setpoint write is refused (checked before anything is stored)."""
        if denied:
            return DENIED
        if isinstance(u, bool) or not isinstance(u, (int, float)) or not math.isfinite(u):
            return NON_FINITE
        return OK if lo <= u <= hi else OUT_OF_RANGE

    def on_setpoint(self, u, setpoint_sample: int | None, now: float, lo: float = 0.0,
                    hi: float = 1.0, denied: bool = False) -> tuple[str, str | None]:
        """Offer a written setpoint: (verdict, the mode change it caused or None)."""
        verdict = self.judge(u, lo, hi, denied)
        if verdict != OK:
            self.refused(verdict)
            return verdict, None
        self.counts["setpoints"] += 1
        self.setpoint, self.setpoint_sample = float(u), setpoint_sample
        if self.mode == LOCAL:
            self.good_writes = self.good_writes + 1 if self.heartbeat_alive(now) else 0
            if self.good_writes >= self.needed:
                return verdict, self._set(REMOTE, f"remote: {self.good_writes} good setpoint writes "
                                                  "with a live heartbeat")
        return verdict, None

    def refused(self, why: str) -> None:
        """A refused setpoint write: counted, and the run of good writes starts again."""
        self.counts[why] = self.counts.get(why, 0) + 1
        self.good_writes = 0

    # ------------------------------------------------------------------ time
    def check(self, now: float) -> str | None:
        """Shed to LOCAL if the heartbeat went quiet; returns the new reason if the mode changed."""
        if self.mode == REMOTE and not self.heartbeat_alive(now):
            quiet = now - self.heartbeat_changed
            return self._set(LOCAL, f"local: heartbeat unchanged for {quiet:.1f} s "
                                    f"(timeout {self.timeout:g} s)")
        return None

    def _set(self, mode: str, reason: str) -> str:
        self.mode, self.reason = mode, reason
        self.good_writes = 0
        self.counts["sheds" if mode == LOCAL else "returns"] += 1
        return reason

    def decide(self, p_g0: float) -> Decision:
        """The input of the next sample: the last good remote setpoint, or the local law on the
        last measured P_G0."""
        if self.mode == REMOTE:
            return Decision(self.setpoint, "remote", self.setpoint_sample)
        self.local_samples += 1
        u = self.p_law.compute(p_g0) if self.local_law == "p" else self.safe_input
        return Decision(min(1.0, max(0.0, u)), "local", None)
