"""The gateway node's parameter table (one table, read by the node; the plant's sample semantics
are perfusion_sim's, so the run's `perfusion_sim` block reaches it unchanged)."""
from __future__ import annotations

from glyco_ros.graph_topics import SUPERVISOR
from glyco_ros.input_gate import FALLBACK_PARAMS, gate_defaults
from glyco_ros.param_table import MODE, USE_SIM_TIME, Param

NODE_PARAMS = {
    "use_sim_time": USE_SIM_TIME, "mode": MODE,
    "tag_map": Param("str", "", description="the OPC UA tag map (YAML; plant_gateway/tag_map.py)"),
    "allow_insecure": Param("bool", False,
                            description="accept a tag map with SecurityPolicy None (loudly logged)"),
    "read_only": Param("bool", False,
                       description="dry run: read and publish, never write a setpoint or heartbeat"),
    "connect_timeout_s": Param("float", 20.0, 0.5, 600.0,
                               description="start: wall seconds to reach the server before giving up"),
    "time_scale": Param("float", 1.0, 1e-6, 1e6, description="wall seconds per plant second (as the DCS)"),
    "setpoint_deadline": Param("float", 0.8, 0.05, 0.95,
                               description="no certified answer this fraction of a sample period after "
                                           "the sample arrived: the fallback is written"),
    "step_timeout_s": Param("float", 4.0, 0.01, 3600.0,
                            description="the first sample: wall seconds to wait for the filter's first "
                                        "answer before its fallback is written (as perfusion_sim)"),
    "samples": Param("int", 0, 0, 10**9,
                     description="stop after the sample with this index (0 = never)"),
    **FALLBACK_PARAMS,     # the input gate's FallbackPolicy: its defaults (CORE) and ranges
    "filter_node": Param("str", "safety_filter",
                         description="node whose u_applied is written (name in this namespace)"),
    "supervisor_node": Param("str", SUPERVISOR,
                             description="node whose scenario/tick is taken (counted; the DCS owns time)"),
    "autostart": Param("bool", False, description="start without a ~/start call"),
}


def core_defaults() -> dict:
    return gate_defaults()
