"""The plant's input as a standard stamped message that says which sample it answers: `sensor_msgs/JointState`.

`u_applied` is published by the safety filter, one per sample: `header.stamp` = the plant time of the
measurement it answers, entries `sample` (the index k), `u_applied` (the input for k) and
`plan.1` … `plan.m` (the inputs the filter's last certified plan holds for samples k+1 … k+m, which
the plant applies if later answers do not arrive; none after a conservative fallback). Named entries
keep the bag readable without our code, like the measurement.
"""
from __future__ import annotations

import math

from sensor_msgs.msg import JointState

FRAME = "perfusion_reactor_input"


def to_joint_state(sample: int, u: float, plan=(), stamp=None) -> JointState:
    msg = JointState()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.header.frame_id = FRAME
    msg.name = ["sample", "u_applied"] + [f"plan.{i + 1}" for i in range(len(plan))]
    msg.position = [float(sample), float(u)] + [float(v) for v in plan]
    return msg


class InputMessageError(ValueError):
    """A u_applied message that cannot be read (wrong shape, missing entries, bad index)."""


def from_joint_state(msg: JointState) -> tuple[int, float, list[float]]:
    """(sample, u, plan); raises InputMessageError. Range checks are the gate's (it counts them)."""
    if len(msg.name) != len(msg.position):
        raise InputMessageError(f"name/position length mismatch ({len(msg.name)} vs {len(msg.position)})")
    if list(msg.name[:2]) != ["sample", "u_applied"]:
        raise InputMessageError(f"expected entries ['sample', 'u_applied', 'plan.1', ...], got "
                                f"{list(msg.name[:3])}")
    expected_plan = [f"plan.{i + 1}" for i in range(len(msg.name) - 2)]
    if list(msg.name[2:]) != expected_plan:
        raise InputMessageError(f"plan entries must be {expected_plan[:2]}..., got {list(msg.name[2:4])}")
    k = msg.position[0]
    if not math.isfinite(k) or k != int(k) or k < 0:
        raise InputMessageError(f"sample must be a non-negative integer, got {k!r}")
    return int(k), float(msg.position[1]), [float(v) for v in msg.position[2:]]
