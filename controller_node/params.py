"""The controller node's parameters: one table (read by the node and the config check). The core's
fields, with PControllerConfig's defaults (CORE) and their ranges, are the core's own table."""
from __future__ import annotations

import dataclasses

from controller_node.p_controller import FIELDS
from glyco_ros.param_table import USE_SIM_TIME, Param

NODE_PARAMS = {
    "seed": Param("int", 0, 0, 2**31 - 1, description="exploration seed"),
    "use_sim_time": USE_SIM_TIME,
    "filter_node": Param("str", "safety_filter", read_only=True,
                         description="node whose u_desired reader must be matched before ~/ready "
                                     "answers success ('' = any reader)"),
    **FIELDS,          # the core's fields: PControllerConfig's defaults and ranges (p_controller.FIELDS)
    "first_sample": Param("int", 0, 0, 10**9,
                          description="a resumed run: its first p_g0 is this sample's (the exploration "
                                      "sequence continues from there)"),
}


def core_defaults() -> dict:
    """The CORE defaults of the table: PControllerConfig's."""
    from controller_node.p_controller import PControllerConfig
    return dataclasses.asdict(PControllerConfig())
