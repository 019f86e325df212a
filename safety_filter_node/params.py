"""FilterConfig from the node's parameter block (the same YAML for the node and in-process runs).

ROS 2 parameters cannot hold a list of mappings, so constraints follow the nav2 pattern: a list of
names, and per name `<name>.signal`, `<name>.sense` (upper | lower), `<name>.bound`,
`<name>.theta_index`.
"""
from __future__ import annotations

import dataclasses

from perfusion_model.operating_point import Q_GLC_REF
from safety_filter_node.answer_msg import SHORT, TYPES
from safety_filter_node.filter_config import FilterConfig

from glyco_ros.graph_topics import SUPERVISOR
from glyco_ros.param_table import CORE, MODE, SEED, USE_SIM_TIME, Param

# what the node declares beyond FilterConfig (one table, read by the node and the config check)
NODE_PARAMS = {
    "seed": SEED, "use_sim_time": USE_SIM_TIME, "mode": MODE,
    # CORE: FilterConfig's (theta range) and PairingConfig's (watchdogs) defaults
    "theta_min": Param("float", CORE, description="lowest accepted theta"),
    "theta_max": Param("float", CORE, description="highest accepted theta"),
    # default: theta_min (initial_theta; the node declares theta itself, its default depends on the range)
    "theta": Param("float_or_list", CORE, read_only=False,
                   description="constraint margin(s), finite, within [theta_min, theta_max] (dynamic "
                               "typing: every rejection goes through the node's validator and is "
                               "counted; default theta_min)"),
    "constraints": Param("str_list", ["q_glc_max"],
                         description="names of the soft constraints; each has <name>.signal/.sense/"
                                     ".bound/.theta_index"),
    "wait_for_adaptor": Param("bool", CORE,
                              description="lockstep: wait for margin_adaptor/status of each sample"),
    "stale_timeout_s": Param("float", CORE, 0.001, 3600.0,
                             description="steady-clock seconds before a missing input triggers the fallback"),
    "grace_s": Param("float", CORE, 0.0, 10.0,
                     description="an early u_desired is used after this long unless a newer one arrives"),
    "early_window_s": Param("float", CORE, 0.0, 3600.0,
                            description="after a fallback, a u_desired this much before the next "
                                        "measurement is its early answer; earlier ones are late"),
    "max_ahead": Param("int", CORE, 0, 10**9,
                       description="a measurement index further ahead is believed only when the next confirms it"),
    "u_desired_type": Param("str", "std_msgs/msg/Float64", choices=TYPES + tuple(SHORT),
                            description="the controller's answer: Float64 (data) or Float64MultiArray "
                                        "(data[0]), unstamped, paired by arrival; JointState, stamped "
                                        "(header.stamp of the measurement or a 'sample' entry), exact"),
    "answer_settle_s": Param("float", CORE, 0.0, 60.0,
                             description="unstamped: after a measurement wait this long and use the "
                                         "newest answer (a periodic controller: >= 2 of its periods)"),
    "answer_deadline_s": Param("float", CORE, 0.0, 3600.0,
                               description="real time: wait at most this long after a measurement for "
                                           "an answer received after it (well inside the plant's "
                                           "period), then use the latest one"),
    "plant_node": Param("str", "perfusion_sim", description="node whose measurement is filtered"),
    "controller_node": Param("str", "controller",
                             description="node whose u_desired is filtered ('' = the only publisher at the "
                                         "first message, trust on first use)"),
    "adaptor_node": Param("str", "margin_adaptor", description="the one node allowed to set theta"),
    "supervisor_node": Param("str", SUPERVISOR,
                             description="the one node allowed to set controller_restarts"),
    "controller_restarts": Param("int", 0, 0, 10**9, read_only=False,
                                 description="set by the supervisor when it respawned the controller: "
                                             "the u_desired pin is released at once, the new process "
                                             "pinned by its first message"),
}


def core_defaults() -> dict:
    """The CORE defaults of the table (FilterConfig's theta range, PairingConfig's watchdogs)."""
    from safety_filter_node.input_pairing import PairingConfig
    cfg = FilterConfig()
    return dict(dataclasses.asdict(PairingConfig()), theta_min=cfg.theta_min, theta_max=cfg.theta_max,
                theta=initial_theta({"theta_min": cfg.theta_min}))

# the safety filter's per-constraint block `<name>: {...}` (one per entry of `constraints`)
CONSTRAINT_BLOCK = {
    "signal": Param("str", "q_glc", description="q_glc | p_g0 | state:<NAME>"),
    "sense": Param("str", "upper", choices=("upper", "lower"), description="bound side"),
    "bound": Param("float", Q_GLC_REF, description="the bound"),
    "theta_index": Param("int", 0, 0, 1000, description="which entry of theta is this constraint's margin"),
}

# + the model
NODE_ONLY = (set(NODE_PARAMS) - {"theta_min", "theta_max"}) | {"reactor"}


def initial_theta(params: dict):
    """The margin(s) a filter starts with: the block's `theta`, else its `theta_min` (else
    FilterConfig's), for the node and the in-process loop alike: a start below theta_min would be
    refused, and the adaptor raises θ from the lowest accepted margin."""
    if "theta" in params:
        return params["theta"]
    return params.get("theta_min", FilterConfig.theta_min)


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
    theta = initial_theta(params)
    theta0 = theta[0] if isinstance(theta, list) else theta
    return FilterConfig.from_dict(dict(scalars, constraints=constraints, theta_default=theta0),
                                  where=where)
