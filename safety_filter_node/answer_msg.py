"""The controller's answer as it comes: the three `u_desired` types the filter accepts (plain Python).

A ROS controller publishes what its framework publishes, so the type is configuration
(`u_desired_type`), never a convention the user must learn:

- `std_msgs/msg/Float64`: `data` is u_d; unstamped, paired by arrival.
- `std_msgs/msg/Float64MultiArray`: `data[0]` is u_d, ros2_control's forward-command convention
  (one joint: exactly one value, as its forward_command_controller rejects a command whose size
  is not the number of joints); unstamped.
- `sensor_msgs/msg/JointState`: stamped. It names the sample it answers by a `name` entry
  "sample" (position = k) or else by `header.stamp` copied from the measurement; u_d is the position
  of name "u_desired" (or position[0] if it has no names). Pairs exactly.

`decode` reads the message's fields by attribute (no message class imported: this stays a core)
and raises AnswerError naming the field, so every malformed answer is rejected and counted.
A non-finite u_d is not a decoding error: it is the controller's answer, and the filter answers
it with its certified fallback at once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from glyco_ros.graph_topics import U_DESIRED_TYPES, u_desired_type_of

FLOAT64, MULTIARRAY, JOINT_STATE = U_DESIRED_TYPES
TYPES = U_DESIRED_TYPES
SHORT = {t.rsplit("/", 1)[-1]: t for t in TYPES}      # --controller-type Float64 -> std_msgs/msg/Float64


class AnswerError(ValueError):
    """An answer the filter cannot read (the field is named)."""


@dataclass(frozen=True)
class Answer:
    u: float
    sample: int | None = None     # stamped by a `sample` entry
    stamp_ns: int | None = None   # stamped by header.stamp

    @property
    def stamped(self) -> bool:
        return self.sample is not None or self.stamp_ns is not None


def full_type(name: str) -> str:
    """'Float64' or 'std_msgs/msg/Float64' -> the full name; ValueError naming the choices."""
    return u_desired_type_of(name or "?")


def is_stamped(msg_type: str) -> bool:
    return full_type(msg_type) == JOINT_STATE


def stamp_ns(stamp) -> int:
    """builtin_interfaces/Time -> ns (the key a stamped answer shares with its measurement)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def decode(msg, msg_type: str) -> Answer:
    if msg_type == FLOAT64:
        return Answer(float(msg.data))
    if msg_type == MULTIARRAY:
        data = list(msg.data)
        if len(data) != 1:
            raise AnswerError(f"Float64MultiArray data: expected 1 value (u_desired, one joint), "
                              f"got {len(data)}")
        return Answer(float(data[0]))
    if msg_type == JOINT_STATE:
        return _joint_state(msg)
    raise AnswerError(f"u_desired_type {msg_type!r} is not one of {', '.join(TYPES)}")


def _joint_state(msg) -> Answer:
    names, pos = list(msg.name), list(msg.position)
    if not names:
        if not pos:
            raise AnswerError("JointState position: empty (u_desired is position[0] without names)")
        return Answer(float(pos[0]), stamp_ns=stamp_ns(msg.header.stamp))
    if len(pos) != len(names):
        raise AnswerError(f"JointState: {len(names)} name(s) but {len(pos)} position(s)")
    by_name = dict(zip(names, pos))
    if "u_desired" not in by_name:
        raise AnswerError(f"JointState name: no 'u_desired' entry (names: {names[:8]})")
    if "sample" not in by_name:
        return Answer(float(by_name["u_desired"]), stamp_ns=stamp_ns(msg.header.stamp))
    k = by_name["sample"]
    if not (math.isfinite(k) and k >= 0 and k == int(k)):
        raise AnswerError(f"JointState 'sample': not a sample index: {k!r}")
    return Answer(float(by_name["u_desired"]), sample=int(k))
