"""`~/ready`: is a volatile hop of the loop connected at the DDS level, not just visible in a graph?

Why: a RELIABLE VOLATILE writer delivers a message only to the readers it has matched when it
writes; a reader matched later never gets it. The loop's start-up answers (the controller's first
u_desired, the filter's first u_applied) are written once, so the supervisor must not start the
plant until the writer's own participant has matched its reader. Seeing both endpoints in the
supervisor's graph proves nothing about that pair (discovery is pairwise), so the node that owns
the endpoint answers `~/ready` (std_srvs/Trigger) from its own endpoint's matched count.

The matched count is per endpoint, the graph listing per node: an endpoint is connected when it has
matched at least as many peers as its own participant lists as QoS-compatible, and the named peer
is among them. A listed peer with incompatible QoS (an operator's transient-local echo) never
matches and is left out, so it cannot hold the start forever; so is a peer of another type on the
topic (a stray node publishing `u_applied` as std_msgs/Float64: DDS never matches it either), which
the answer names instead (`graph_topics.conflicts`), also once connected.
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence

from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

from glyco_ros.graph_topics import conflicts, type_name

Check = Callable[[], Optional[str]]   # None: connected; else what is missing, in words


def _compatible(writer, reader) -> bool:
    """Reliability and durability, the two policies our endpoints set (rclpy's qos_check_compatible
    reads an unset deadline of ours against the graph's 'infinite' as a mismatch)."""
    return not ((writer.reliability == ReliabilityPolicy.BEST_EFFORT
                 and reader.reliability == ReliabilityPolicy.RELIABLE)
                or (writer.durability == DurabilityPolicy.VOLATILE
                    and reader.durability == DurabilityPolicy.TRANSIENT_LOCAL))


def _fqn(info) -> str:
    return f"{info.node_namespace.rstrip('/')}/{info.node_name}"


def _missing(topic: str, matched: int, peers: list, want: Optional[str], role: str) -> Optional[str]:
    names = {_fqn(i) for i in peers}
    if want and want not in names:
        return f"{topic}: no {role} of {want} discovered yet"
    if matched < max(1, len(peers)):
        return f"{topic}: {matched} of {max(1, len(peers))} {role}(s) matched"
    return None


def _check(endpoint, listed, matched, writes: bool, peer: Optional[str], role: str) -> Check:
    topic = endpoint.topic_name
    own_type = type_name(endpoint.msg_type)

    def check() -> Optional[str]:
        infos = listed(topic)
        peers = [i for i in infos if i.topic_type == own_type and
                 (_compatible(endpoint.qos_profile, i.qos_profile) if writes
                  else _compatible(i.qos_profile, endpoint.qos_profile))]
        sides = ((), infos) if writes else (infos, ())       # (publishers, subscriptions)
        check.conflicts = conflicts(topic, own_type, *sides)
        return _missing(topic, matched(), peers, peer, role)
    check.conflicts = []
    return check


def writer_check(node, publisher, reader_node: Optional[str] = None) -> Check:
    """Connected once `publisher` has matched every compatible reader its node's graph lists on its
    topic, `reader_node` (a fully-qualified node name, or None: anyone) among them."""
    return _check(publisher, node.get_subscriptions_info_by_topic, publisher.get_subscription_count,
                  True, reader_node, "reader")


def reader_check(node, subscription, writer_node: Optional[str] = None) -> Check:
    """Connected once `subscription` has matched every compatible writer its node's graph lists on
    its topic, `writer_node` (a fully-qualified node name, or None: anyone) among them."""
    return _check(subscription, node.get_publishers_info_by_topic, subscription.get_publisher_count,
                  False, writer_node, "writer")


def serve_ready(node, checks: Sequence[Check]) -> None:
    """Offer `~/ready`: success when every check passes; the message says what is still missing,
    or "connected", followed by any foreign-typed peer on the checked topics ("type conflict: ...")."""
    from std_srvs.srv import Trigger

    def on_ready(_request, response):
        missing = [m for m in (c() for c in checks) if m]
        found = [x for c in checks for x in getattr(c, "conflicts", [])]
        response.success = not missing
        response.message = "; ".join(missing) or "connected"
        if found:
            response.message += "; type conflict: " + "; ".join(found)
        return response
    node.create_service(Trigger, "~/ready", on_ready)
