"""The controller node's parameters: one table (read by the node and the config check). The core's
fields take PControllerConfig's defaults (CORE); the table adds the node's ranges."""
from __future__ import annotations

import dataclasses

from glyco_ros.param_table import CORE, USE_SIM_TIME, Param

NODE_PARAMS = {
    "seed": Param("int", 0, 0, 2**31 - 1, description="exploration seed"),
    "use_sim_time": USE_SIM_TIME,
    "filter_node": Param("str", "safety_filter", read_only=True,
                         description="node whose u_desired reader must be matched before ~/ready "
                                     "answers success ('' = any reader)"),
    "u0": Param("float", CORE, 0.0, 1.0, description="baseline input"),
    "p_g0_opt": Param("float", CORE, 0.0, 100.0, description="P_G0 set point, %"),
    "gain_per_point": Param("float", CORE, -10.0, 10.0, description="du per percentage point of P_G0 error"),
    "exploration": Param("float", CORE, 0.0, 0.99, description="relative explorative noise on u0"),
    "exploration_hold_samples": Param("int", CORE, 1, 100000, description="samples each exploration draw is held"),
    "first_sample": Param("int", 0, 0, 10**9,
                          description="a resumed run: its first p_g0 is this sample's (the exploration "
                                      "sequence continues from there)"),
}


def core_defaults() -> dict:
    """The CORE defaults of the table: PControllerConfig's."""
    from controller_node.p_controller import PControllerConfig
    return dataclasses.asdict(PControllerConfig())
