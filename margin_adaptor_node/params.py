"""The adaptor node's parameters beyond AdaptorConfig: one table (read by the node and the config check)."""
from __future__ import annotations

from glyco_ros.param_table import SEED, USE_SIM_TIME, Param

NODE_PARAMS = {
    "seed": SEED, "use_sim_time": USE_SIM_TIME,
    "state_path": Param("str", "", description="JSON file of the adaptor state ('' = none)"),
    "set_timeout_s": Param("float", 5.0, 0.001, 3600.0, read_only=False,
                           description="steady s to wait for the filter's answer to a theta request"),
    "filter_node": Param("str", "safety_filter", description="node whose theta this adaptor sets"),
    "plant_node": Param("str", "perfusion_sim", description="node whose measurement is accounted"),
    "status_timeout_s": Param("float", 1.0, 0.001, 3600.0,
                              description="steady s to wait for the filter's status of k-1"),
}
