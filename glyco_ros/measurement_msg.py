"""The plant's measurement as a standard, self-describing message: `sensor_msgs/JointState`.

JointState is the standard stamped message with named float64 entries, so a recording can be read
without our code: `name[i]` says what `position[i]` is. Units: t_min in minutes since the run
started, q_glc in pmol/(cell day), p_g0 in %, mu in 1/day, x.<species> in mM. `sample` is the step
index k; it is how the nodes pair messages in lockstep (docs/ros_graph.md). `input_source` says
where the input of sample k-1 (the one that produced this measurement) came from: index into
INPUT_SOURCES (0 = the filter's answer, 1 = its certified plan, 2 = hold, 3 = safe input), -1 for
the initial state.
"""
from __future__ import annotations

import math

import numpy as np
from sensor_msgs.msg import JointState

from glyco_ros.measurement_names import INPUT_SOURCES, NAMES, SCALARS
from perfusion_model.reactor import STATE_NAMES


def to_joint_state(m, disturbance_scale: float, stamp=None,
                   input_source: str | None = None) -> JointState:
    """`m`: a perfusion_sim.simulator.Measurement (read by attribute: the codec needs no simulator)."""
    msg = JointState()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.header.frame_id = "perfusion_reactor"
    msg.name = NAMES
    msg.position = [float(m.k), m.t_min, m.q_glc, m.p_g0, m.q_glc_nominal, m.p_g0_true, m.mu,
                    m.u_applied, m.delay_min, float(disturbance_scale),
                    float(-1 if input_source is None else INPUT_SOURCES.index(input_source))] + \
        [float(v) for v in m.x]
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
    out["sample"] = int(values["sample"]) if math.isfinite(values["sample"]) and \
        values["sample"] == int(values["sample"]) and 0 <= values["sample"] < 2**53 else -1
    if out["sample"] < 0:
        raise MeasurementError(f"sample must be a non-negative integer, got {values['sample']!r}")
    out["x"] = np.array([values[f"x.{s}"] for s in STATE_NAMES], dtype=float)
    out["invalid"] = bad
    return out
