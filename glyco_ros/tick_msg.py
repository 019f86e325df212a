"""`scenario/tick` as a standard stamped message that can carry an auth tag: `sensor_msgs/JointState`
with one named entry, `sample` = k (the supervisor has applied the scenario's events due at k).

Why not std_msgs/Int64 (as before issue #24): a tick lets the plant step, so it is authenticated
(glyco_ros.message_auth), and Int64 has no field for the tag; JointState's header.frame_id does,
like the measurement's and u_applied's, and the bag still reads without our code.
"""
from __future__ import annotations

import math

from sensor_msgs.msg import JointState

FRAME = "scenario_tick"


def to_joint_state(k: int) -> JointState:
    msg = JointState(name=["sample"], position=[float(k)])
    msg.header.frame_id = FRAME
    return msg


class TickError(ValueError):
    """A tick that does not name one non-negative integer sample."""


def from_joint_state(msg: JointState) -> int:
    if list(msg.name) != ["sample"] or len(msg.position) != 1:
        raise TickError(f"expected one entry 'sample', got {list(msg.name)[:3]}")
    k = msg.position[0]
    if not math.isfinite(k) or k != int(k) or not 0 <= k < 2**53:
        raise TickError(f"sample must be a non-negative integer, got {k!r}")
    return int(k)
