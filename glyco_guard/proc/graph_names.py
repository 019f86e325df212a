"""The graph's names, one place: its namespace, its nodes and the module each node runs."""
from glyco_ros.graph_topics import NODES, SUPERVISOR  # noqa: F401  (the one list, re-exported)

NAMESPACE = "/perfusion"
MODULES = {"perfusion_sim": "perfusion_sim.node", "controller": "controller_node.node",
           "safety_filter": "safety_filter_node.node", "margin_adaptor": "margin_adaptor_node.node",
           "audit_recorder": "audit_recorder.node"}
LIVE_VIEW_NODE = "glyco_guard_live_view"   # the operators' view: its readers are not the graph's
