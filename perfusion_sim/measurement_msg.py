"""The plant's measurement as a standard, self-describing message: `sensor_msgs/JointState`.

JointState is the standard stamped message with named float64 entries, so a recording can be read
without our code: `name[i]` says what `position[i]` is. Units: t_min in minutes since the run
started, q_glc in pmol/(cell day), p_g0 in %, mu in 1/day, x.<species> in mM. `sample` is the step
index k; it is how the nodes pair messages in lockstep (docs/ros_graph.md).
"""
from __future__ import annotations

import math

import numpy as np
from sensor_msgs.msg import JointState

from .reactor import STATE_NAMES
from .simulator import Measurement

SCALARS = ("sample", "t_min", "q_glc", "p_g0", "q_glc_nominal", "p_g0_true", "mu", "u_applied",
           "delay_min", "disturbance_scale")
NAMES = list(SCALARS) + [f"x.{s}" for s in STATE_NAMES]


def to_joint_state(m: Measurement, disturbance_scale: float, stamp=None) -> JointState:
    msg = JointState()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.header.frame_id = "perfusion_reactor"
    msg.name = NAMES
    msg.position = [float(m.k), m.t_min, m.q_glc, m.p_g0, m.q_glc_nominal, m.p_g0_true, m.mu,
                    m.u_applied, m.delay_min, float(disturbance_scale)] + [float(v) for v in m.x]
    return msg


class MeasurementError(ValueError):
    """A measurement message that cannot be used (missing names, non-finite values, wrong sizes)."""


def from_joint_state(msg: JointState) -> dict:
    """{'sample': int, 'q_glc': float, ..., 'x': ndarray(22)}; raises MeasurementError if unusable."""
    if len(msg.name) != len(msg.position):
        raise MeasurementError(f"name/position length mismatch ({len(msg.name)} vs {len(msg.position)})")
    values = dict(zip(msg.name, msg.position))
    missing = [n for n in NAMES if n not in values]
    if missing:
        raise MeasurementError(f"missing entries {missing[:3]}{'...' if len(missing) > 3 else ''}")
    bad = [n for n in ("sample", "q_glc", "p_g0") + tuple(NAMES[len(SCALARS):])
           if not math.isfinite(values[n])]
    out = {n: values[n] for n in SCALARS}
    out["sample"] = int(values["sample"]) if math.isfinite(values["sample"]) else -1
    out["x"] = np.array([values[f"x.{s}"] for s in STATE_NAMES], dtype=float)
    out["invalid"] = bad
    return out
