"""The graph's QoS, one table keyed by topic: what its writer offers and what its readers keep.

Why per topic and not per name: the same name (`RELIABLE`, `LATCHED`) stood for depth 10 in one node
and 50 in another, so a reader and the writer it matches were tuned in different files. Every
endpoint of the graph takes its profile from here (`writer`, `reader`, `monitor`); the recorder
derives its own from what the writers offer (audit_recorder/qos_map.py, depth >= 1000).

- latched topics (transient local, writer depth 1): a late joiner gets the newest sample;
- a reader keeps more than the writer (50): a flood from another writer on the topic must not push
  the plant's sample out of the queue before it is taken (KEEP_LAST is per reader, across writers);
- `monitor`: the supervisor, outside the lockstep barrier for the topics it watches, keeps 1000 so
  a momentary stall never lets a newer sample overwrite one it has not read yet.
"""
from __future__ import annotations

from dataclasses import dataclass

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy


@dataclass(frozen=True)
class TopicQos:
    writer_depth: int
    reader_depth: int
    latched: bool = False      # transient local (late joiners get the writer's history)

    def profile(self, depth: int) -> QoSProfile:
        return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL if self.latched
                          else DurabilityPolicy.VOLATILE)


# topic as the nodes name it (relative to the graph's namespace; '/...' global) -> its QoS
TOPICS: dict[str, TopicQos] = {
    "measurement": TopicQos(1, 50, latched=True),
    "q_glc": TopicQos(1, 1, latched=True),
    "p_g0": TopicQos(1, 1, latched=True),
    "u_desired": TopicQos(10, 50),
    "u_applied": TopicQos(50, 50),
    "scenario/tick": TopicQos(10, 50),
    # a node's ~/status (safety_filter/status, margin_adaptor/status)
    "status": TopicQos(10, 10, latched=True),
    "/diagnostics": TopicQos(1, 50),
    "/clock": TopicQos(10, 10),
}
MONITOR_DEPTH = 1000


def _entry(topic: str) -> TopicQos:
    if topic in TOPICS:
        return TOPICS[topic]
    if topic == "~/status" or topic.endswith("/status"):
        return TOPICS["status"]
    raise KeyError(f"no QoS for topic {topic!r}: add it to glyco_ros/qos.py TOPICS")


def writer(topic: str) -> QoSProfile:
    """The profile the graph's writer of `topic` offers."""
    e = _entry(topic)
    return e.profile(e.writer_depth)


def reader(topic: str) -> QoSProfile:
    """The profile a graph node reads `topic` with."""
    e = _entry(topic)
    return e.profile(e.reader_depth)


def monitor(topic: str) -> QoSProfile:
    """The supervisor's reader of `topic`: the topic's durability, MONITOR_DEPTH deep."""
    return _entry(topic).profile(MONITOR_DEPTH)


def newest(topic: str) -> QoSProfile:
    """Depth 1 with the topic's durability: an endpoint that needs only the latest message (a test
    tool's reader, an intruder's writer of large messages)."""
    return _entry(topic).profile(1)
