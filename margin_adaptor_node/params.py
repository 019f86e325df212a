"""The adaptor node's parameters beyond AdaptorConfig: one table (read by the node and the config check)."""
from __future__ import annotations

from glyco_ros.param_table import MODE, SEED, USE_SIM_TIME, Param

NODE_PARAMS = {
    "seed": SEED, "use_sim_time": USE_SIM_TIME,
    "mode": MODE,    # lockstep: diagnostics stamped with the plant time of the sample handled
    "state_path": Param("str", "", description="JSON file of the complete adaptor state ('' = not persisted)"),
    "set_timeout_s": Param("float", 5.0, 0.001, 3600.0, read_only=False,
                           description="steady seconds to wait for the filter's answer to a theta request"),
    "filter_node": Param("str", "safety_filter", description="node whose 'theta' parameter this adaptor sets"),
    "plant_node": Param("str", "perfusion_sim", description="node whose measurement is accounted"),
    "status_timeout_s": Param("float", 1.0, 0.001, 3600.0,
                              description="steady seconds to wait for the filter's status of sample k-1 "
                                          "before the cost of k is told unattributed"),
}
