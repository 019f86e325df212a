"""Recorder-side translations of ROS types: the publishers' QoS into the bag's (rosbags) and into
one subscription QoS that matches them all, and a type name into its message class. Shared by the
recorder, the run's message counter and the live view, so all three subscribe the same way."""
from __future__ import annotations

import importlib

from rclpy.duration import Infinite
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)


def _qos_time(duration) -> QosTime:
    if duration.nanoseconds >= Infinite.nanoseconds:
        return QosTime(2147483647, 4294967295)  # rmw's "infinite", as rosbag2 stores it
    return QosTime(*divmod(duration.nanoseconds, 10**9))


def to_bag_qos(p: QoSProfile) -> Qos:
    """rclpy QoS (as offered by a publisher) -> rosbags Qos for the bag's offered_qos_profiles."""
    return Qos(QosHistory(int(p.history)), p.depth, QosReliability(int(p.reliability)),
               QosDurability(int(p.durability)), _qos_time(p.deadline), _qos_time(p.lifespan),
               QosLiveliness(int(p.liveliness)), _qos_time(p.liveliness_lease_duration),
               p.avoid_ros_namespace_conventions)


def subscription_qos(offered: list[QoSProfile], depth: int = 1000) -> QoSProfile:
    """Match all publishers: reliable/transient_local only if every publisher offers it.

    The history is KEEP_LAST with at least `depth` (and at least every publisher's depth), never the
    publisher's depth alone: a latched depth-1 topic would otherwise overwrite every sample the recorder
    has not taken yet. Not KEEP_ALL: a full reliable KEEP_ALL reader would block the publishers, and
    the recorder must never slow the loop it records."""
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max([depth] + [p.depth for p in offered
                             if p.history == HistoryPolicy.KEEP_LAST and 0 < p.depth < 2**31]),
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def message_class(msgtype: str):
    """'pkg/msg/Name' -> the Python message class (imported on first use)."""
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
