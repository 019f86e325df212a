"""FilterConfig from the node's parameter block (the same YAML for the node and in-process runs).

ROS 2 parameters cannot hold a list of mappings, so constraints follow the nav2 pattern: a list of
names, and per name `<name>.signal`, `<name>.sense` (upper | lower), `<name>.bound`,
`<name>.theta_index`.
"""
from __future__ import annotations

from safety_filter_node.predictive_filter import FilterConfig

from glyco_ros.param_table import MODE, SEED, USE_SIM_TIME, Param

# what the node declares beyond FilterConfig (one table, read by the node and the config check)
NODE_PARAMS = {
    "seed": SEED, "use_sim_time": USE_SIM_TIME, "mode": MODE,
    "theta_min": Param("float", 0.0, description="lowest accepted theta"),
    "theta_max": Param("float", 0.2, description="highest accepted theta"),
    "theta": Param("float_or_list", 0.0, read_only=False,
                   description="constraint margin(s), within [theta_min, theta_max]"),
    "constraints": Param("str_list", ["q_glc_max"],
                         description="names of the soft constraints (one block each)"),
    "wait_for_adaptor": Param("bool", False,
                              description="lockstep: wait for margin_adaptor/status of each sample"),
    "stale_timeout_s": Param("float", 2.0, 0.001, 3600.0,
                             description="steady s before a missing input triggers the fallback"),
    "grace_s": Param("float", 0.02, 0.0, 10.0,
                     description="an early u_desired is used after this long unless a newer one comes"),
    "max_ahead": Param("int", 12, 0, 10**9,
                       description="a measurement index further ahead needs the next to confirm it"),
    "plant_node": Param("str", "perfusion_sim", description="node whose measurement is filtered"),
    "controller_node": Param("str", "controller",
                             description="node whose u_desired is filtered ('' = trust on first use)"),
    "adaptor_node": Param("str", "margin_adaptor", description="the one node allowed to set theta"),
}

# the safety filter's per-constraint block `<name>: {...}` (one per entry of `constraints`)
CONSTRAINT_BLOCK = {
    "signal": Param("str", "q_glc", description="q_glc | p_g0 | state:<NAME>"),
    "sense": Param("str", "upper", choices=("upper", "lower")),
    "bound": Param("float", 1.67),
    "theta_index": Param("int", 0, 0, 1000),
}

# + the model
NODE_ONLY = (set(NODE_PARAMS) - {"theta_min", "theta_max"}) | {"reactor"}


def filter_config_from_params(params: dict, where: str = "safety_filter") -> FilterConfig:
    names = params.get("constraints", ["q_glc_max"])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"{where}.constraints: must be a list of constraint names, got {names!r}")
    constraints = []
    for name in names:
        spec = params.get(name)
        if not isinstance(spec, dict):
            raise ValueError(f"{where}.{name}: missing (signal, sense, bound, theta_index)")
        sense = spec.get("sense", "upper")
        if sense not in ("upper", "lower"):
            raise ValueError(f"{where}.{name}.sense: must be upper or lower, got {sense!r}")
        constraints.append({"name": name, "signal": spec.get("signal"), sense: spec.get("bound"),
                            "theta_index": spec.get("theta_index", 0)})
    # a block of a constraint no longer listed (an overlay changed `constraints`) is ignored, as
    # the node ignores parameters it does not declare
    scalars = {k: v for k, v in params.items()
               if k not in NODE_ONLY and k not in names
               and not (isinstance(v, dict) and k not in FilterConfig.__dataclass_fields__)}
    theta = params.get("theta", params.get("theta_min", 0.0))
    theta0 = theta[0] if isinstance(theta, list) else theta
    return FilterConfig.from_dict(dict(scalars, constraints=constraints, theta_default=theta0),
                                  where=where)
