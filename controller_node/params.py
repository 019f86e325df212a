"""The controller node's parameters beyond PControllerConfig: one table (read by the node and the config check)."""
from __future__ import annotations

from glyco_ros.param_table import CORE, SEED, USE_SIM_TIME, Param

# core fields: the node's descriptor ranges
NODE_PARAMS = {
    "seed": SEED, "use_sim_time": USE_SIM_TIME,
    "u0": Param("float", CORE, 0.0, 1.0), "p_g0_opt": Param("float", CORE, 0.0, 100.0),
    "gain_per_point": Param("float", CORE, -10.0, 10.0),
    "exploration": Param("float", CORE, 0.0, 0.99),
    "exploration_hold_samples": Param("int", CORE, 1, 100000),
}
