"""The graph's own topics and their declared types: one table for every node that subscribes by
name (the recorder, the run's counter and readiness, the live view).

Why declared, not discovered: DDS matches endpoints by topic *and* type, and one participant can
hold only one type per topic. A reader created with the first type discovered takes an intruder's
type if the intruder was first (an old node publishing `u_applied` as std_msgs/Float64), and then
never matches the graph's own writer. With the table, a foreign-typed endpoint is named as such
(`conflicts`) and left out of every readiness count, instead of blocking or blinding the graph.
"""
from __future__ import annotations

# the graph's node names, one list (glyco_guard.proc.graph_names re-exports it with the namespace; the
# node packages' parameter tables name their peers with these)
PLANT, CONTROLLER, FILTER, ADAPTOR, RECORDER = NODES = (
    "perfusion_sim", "controller", "safety_filter", "margin_adaptor", "audit_recorder")
SUPERVISOR = "glyco_guard_supervisor"      # glyco-guard run's own node: the scenario executor

NAMESPACED = {
    "measurement": "sensor_msgs/msg/JointState",
    "u_desired": "std_msgs/msg/Float64",
    "u_applied": "sensor_msgs/msg/JointState",
    "q_glc": "std_msgs/msg/Float64",
    "p_g0": "std_msgs/msg/Float64",
    "safety_filter/status": "diagnostic_msgs/msg/DiagnosticStatus",
    "margin_adaptor/status": "diagnostic_msgs/msg/DiagnosticStatus",
    "scenario/tick": "sensor_msgs/msg/JointState",
}
# the node that writes each of the graph's per-sample topics (relative to the graph's namespace): a
# writer of another node there is foreign (the recorder records it only up to a rate budget)
WRITERS = {
    "measurement": PLANT,
    "q_glc": PLANT,
    "p_g0": PLANT,
    "u_desired": CONTROLLER,
    "u_applied": FILTER,
    f"{FILTER}/status": FILTER,
    f"{ADAPTOR}/status": ADAPTOR,
    "scenario/tick": SUPERVISOR,
}
GLOBAL = {
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/parameter_events": "rcl_interfaces/msg/ParameterEvent",
    "/clock": "rosgraph_msgs/msg/Clock",
}


# the controller's answer comes as the controller sends it: the run's configuration names the type
# (safety_filter `u_desired_type`, `glyco-guard run --controller-type`); the filter decodes each
U_DESIRED_TYPES = ("std_msgs/msg/Float64", "std_msgs/msg/Float64MultiArray", "sensor_msgs/msg/JointState")


def u_desired_type_of(name: str | None) -> str:
    """'JointState' or 'sensor_msgs/msg/JointState' (None: the default) -> the full type name."""
    if not name:
        return NAMESPACED["u_desired"]
    full = next((t for t in U_DESIRED_TYPES if name in (t, t.rsplit("/", 1)[-1])), None)
    if full is None:
        raise ValueError(f"u_desired_type: must be one of {', '.join(U_DESIRED_TYPES)}, got {name!r}")
    return full


def namespaced(u_desired_type: str | None = None) -> dict[str, str]:
    """The graph's relative topics and types, with u_desired of the configured type."""
    return dict(NAMESPACED, u_desired=u_desired_type_of(u_desired_type))


def topic_types(namespace: str, u_desired_type: str | None = None) -> dict[str, str]:
    """Fully qualified topic -> declared type, for the graph in `namespace` ('/perfusion')."""
    ns = namespace.rstrip("/")
    return {**{f"{ns}/{t}": ty for t, ty in namespaced(u_desired_type).items()}, **GLOBAL}


def declared_type(topic: str, namespace: str, u_desired_type: str | None = None) -> str | None:
    """The graph's type of fully qualified `topic`, or None for a topic that is not the graph's."""
    return topic_types(namespace, u_desired_type).get(topic)


def declared_writer(topic: str, namespace: str) -> str | None:
    """Fully qualified node that writes `topic` in the graph, or None (any node may: /diagnostics)."""
    ns = namespace.rstrip("/")
    for rel, node in WRITERS.items():
        if topic == f"{ns}/{rel}":
            return f"{ns}/{node}"
    return None


def type_name(msg_class) -> str:
    """'pkg/msg/Name' of a generated message class (sensor_msgs.msg._joint_state.JointState)."""
    pkg, kind = msg_class.__module__.split(".")[:2]
    return f"{pkg}/{kind}/{msg_class.__name__}"


def node_of(info) -> str:
    """Fully qualified node name of an endpoint info (rclpy TopicEndpointInfo or alike)."""
    return f"{info.node_namespace.rstrip('/')}/{info.node_name}"


def own(infos, declared: str | None) -> list:
    """The endpoints of the graph's type (all of them for a topic the table does not declare)."""
    return [i for i in infos if declared is None or i.topic_type == declared]


def conflicts(topic: str, declared: str | None, publishers=(), subscriptions=()) -> list[str]:
    """One line per foreign-typed endpoint on `topic`, naming its node and both types."""
    if declared is None:
        return []
    out = []
    for role, infos in (("publishes", publishers), ("subscribes", subscriptions)):
        # an endpoint seen before its node's name (discovery sends them apart) is named on a
        # later look, once its node is known: never as _NODE_NAME_UNKNOWN_
        for who in sorted({(node_of(i), i.topic_type) for i in infos if i.topic_type != declared
                           and not i.node_name.startswith("_NODE_NAME_UNKNOWN_")}):
            out.append(f"node {who[0]} {role} {topic} as {who[1]}, the graph expects {declared}")
    return out
