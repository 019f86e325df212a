"""Every node's parameter names, types and ranges, for checking a params file before anything starts.

One source per value: the cores' config dataclasses define their own fields and defaults (read here
with `dataclasses.asdict`, exactly as the nodes declare them); `NODE_EXTRAS` is the ONE table per
node of what a node declares beyond its core (watchdogs, modes, file paths, the recorder's knobs),
with the type, the default and the range the node's descriptor gives it. config_validation.py uses
both; the nodes are meant to declare their extras from this table too, so a name or range cannot
drift between the node and the check. Plain Python: no rclpy.
"""
from __future__ import annotations

import dataclasses

from audit_recorder.params import NODE_PARAMS as _RECORDER
from controller_node import params as _controller_params
from controller_node.params import NODE_PARAMS as _CONTROLLER
from glyco_guard.params.scenario_events import EVENT_KEYS  # noqa: F401  (re-exported for the check)
from glyco_ros.param_table import CORE, SEED, WILDCARD, Param  # noqa: F401  (re-exported for the check)
from margin_adaptor_node.params import NODE_PARAMS as _ADAPTOR
from perfusion_sim import params as _plant_params
from perfusion_sim.params import NODE_PARAMS as _PLANT
from safety_filter_node import params as _filter_params
from safety_filter_node.params import CONSTRAINT_BLOCK, NODE_PARAMS as _FILTER  # noqa: F401

NODE_EXTRAS: dict[str, dict[str, Param]] = {
    "perfusion_sim": _PLANT, "controller": _CONTROLLER, "safety_filter": _FILTER,
    "margin_adaptor": _ADAPTOR, "audit_recorder": _RECORDER,
    # read by glyco-guard itself (glyco-guard run, the experiments), not by a node
    "scenario": {
        "seed": SEED,
        "samples": Param("int", 300, 0, 10**9, description="samples to run (a cap with stop_after_windows)"),
        "filter": Param("bool", True, description="in-process: run the safety filter"),
        "adaptor": Param("bool", True, description="run the margin adaptor"),
        "theta": Param("number", None, -1e6, 1e6, description="fixed margin for the filter"),
        "stop_after_windows": Param("int", None, 1, 10**6,
                                    description="stop once the adaptor reports this many windows"),
        "ceiling": Param("bool", False, description="analysis: add this plant's ceiling (oracle filter)"),
        "ceiling_thetas": Param("float_or_list", [0.0, 0.01, 0.02],
                                description="analysis: the fixed margins the oracle ceiling tries"),
    },
}


# the packages whose table has CORE entries: where those defaults come from (each package's own)
_CORE_DEFAULTS = {"perfusion_sim": _plant_params.core_defaults, "controller": _controller_params.core_defaults,
                  "safety_filter": _filter_params.core_defaults}


def default(node: str, key: str):
    """The default a node declares for a table entry, a CORE one read from its core dataclass."""
    p = NODE_EXTRAS[node][key]
    if p.default is not CORE:
        return p.default
    return _CORE_DEFAULTS[node]()[key]


# scenario.sweep (config/theta_sweep.yaml); scenario.events[i]: scenario_events.EVENT_KEYS
SWEEP_KEYS = {"points": Param("int", 16, 2, 10_000), "theta_max": Param("number", 0.1, 0.0, 1e6),
              "seeds": Param("int", 4, 1, 10_000), "windows": Param("int", 6, 1, 10**6),
              "warmup": Param("int", 96, 0, 10**6)}


def core_trees() -> dict[str, dict]:
    """{node: nested defaults} of the core config dataclasses, as the nodes declare them."""
    from controller_node.p_controller import PControllerConfig
    from margin_adaptor_node.adaptor_config import AdaptorConfig
    from perfusion_model.glycosylation import MichaelisMentenG0
    from perfusion_model.reactor import ReactorConfig
    from perfusion_sim.simulator import UncertaintyConfig
    from safety_filter_node.filter_config import FilterConfig

    reactor = dataclasses.asdict(ReactorConfig())
    filter_scalars = {f.name: getattr(FilterConfig(), f.name) for f in dataclasses.fields(FilterConfig)
                      if f.name not in ("constraints", "glycosylation", "theta_default")}
    return {
        # uncertainty keeps disturbance_scale: the in-process plant reads it from this block
        "perfusion_sim": {"reactor": reactor, "uncertainty": dataclasses.asdict(UncertaintyConfig()),
                          "glycosylation": {"model": "michaelis_menten",
                                            **dataclasses.asdict(MichaelisMentenG0())}},
        "controller": dataclasses.asdict(PControllerConfig()),
        "safety_filter": dict(filter_scalars, reactor=reactor),
        "margin_adaptor": AdaptorConfig().to_dict(),
        "audit_recorder": {},
        "scenario": {},
    }


def vector_fields() -> set[str]:
    """Dotted names whose core field takes a scalar or a list (annotated `float | tuple`)."""
    from margin_adaptor_node.fdsa import FdsaConfig
    return {f"fdsa.{f.name}" for f in dataclasses.fields(FdsaConfig) if "tuple" in str(f.type)}
