"""FilterConfig from the node's parameter block (the same YAML for the node and in-process runs).

ROS 2 parameters cannot hold a list of mappings, so constraints follow the nav2 pattern: a list of
names, and per name `<name>.signal`, `<name>.sense` (upper | lower), `<name>.bound`,
`<name>.theta_index`.
"""
from __future__ import annotations

from safety_filter_node.predictive_filter import FilterConfig

from glyco_guard.param_schema import NODE_EXTRAS  # noqa: E402

# what the node declares beyond FilterConfig (one table: glyco_guard/param_schema.py), + the model
NODE_ONLY = (set(NODE_EXTRAS["safety_filter"]) - {"theta_min", "theta_max"}) | {"reactor"}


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
