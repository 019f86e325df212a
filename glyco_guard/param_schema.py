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
from dataclasses import dataclass

CORE = object()   # default: the core dataclass's (the entry only adds the node's range)


@dataclass(frozen=True)
class Param:
    """kind: float | int | bool | str | str_list | float_or_list | number (int or float: read by
    glyco-guard itself, never by a ROS node, so no ROS typing applies)."""

    kind: str
    default: object = None
    lo: float | None = None
    hi: float | None = None
    choices: tuple = ()
    read_only: bool = True
    description: str = ""


SEED = Param("int", 0, 0, 2**31 - 1, description="seed; each node derives its own stream from it")
USE_SIM_TIME = Param("bool", False, description="rclpy: use /clock")
MODE = Param("str", "lockstep", choices=("lockstep", "realtime"),
             description="lockstep (sim time, waits for u_applied) or realtime")

# keys a `/**` block may set (they reach every node's block)
WILDCARD = {"seed": SEED, "use_sim_time": USE_SIM_TIME}

NODE_EXTRAS: dict[str, dict[str, Param]] = {
    "perfusion_sim": {
        "seed": SEED, "use_sim_time": USE_SIM_TIME, "mode": MODE,
        "u_initial": Param("float", 0.857, 0.0, 1.0, description="start at the steady state of this u"),
        "disturbance_scale": Param("float", 1.0, 0.0, 10.0, read_only=False,
                                   description="scales every uncertainty from the next sample on"),
        "time_scale": Param("float", 1.0, 1e-6, 1e6, description="realtime: wall s per plant s"),
        "samples": Param("int", 0, 0, 10**9, description="stop after this many samples (0 = never)"),
        "step_timeout_s": Param("float", 4.0, 0.01, 3600.0, read_only=False,
                                description="lockstep: wall s to wait for u_applied"),
        "missed_step_policy": Param("str", "plan", choices=("plan", "hold", "safe"),
                                    description="no certified input in time: plan (the filter's last "
                                                "certified plan, then safe_input), hold, or safe"),
        "hold_max_samples": Param("int", 3, 0, 288, description="hold: samples held before safe_input"),
        "safe_input": Param("float", 1.0, 0.0, 1.0, description="the conservative input"),
        "filter_node": Param("str", "safety_filter", description="node whose u_applied is applied"),
        "supervisor_node": Param("str", "glyco_guard_supervisor",
                                 description="node whose scenario/tick is accepted"),
        "wait_for_tick": Param("bool", False, description="lockstep: also wait for scenario/tick k"),
        "autostart": Param("bool", False, description="start stepping without a ~/start call"),
        "first_sample": Param("int", 0, 0, 10**9, description="start at this sample (a resumed run)"),
    },
    "controller": {
        "seed": SEED, "use_sim_time": USE_SIM_TIME,
        # core fields: the node's descriptor ranges
        "u0": Param("float", CORE, 0.0, 1.0), "p_g0_opt": Param("float", CORE, 0.0, 100.0),
        "gain_per_point": Param("float", CORE, -10.0, 10.0),
        "exploration": Param("float", CORE, 0.0, 0.99),
        "exploration_hold_samples": Param("int", CORE, 1, 100000),
    },
    "safety_filter": {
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
    },
    "margin_adaptor": {
        "seed": SEED, "use_sim_time": USE_SIM_TIME,
        "state_path": Param("str", "", description="JSON file of the adaptor state ('' = none)"),
        "set_timeout_s": Param("float", 5.0, 0.001, 3600.0, read_only=False,
                               description="steady s to wait for the filter's answer to a theta request"),
        "filter_node": Param("str", "safety_filter", description="node whose theta this adaptor sets"),
        "plant_node": Param("str", "perfusion_sim", description="node whose measurement is accounted"),
        "status_timeout_s": Param("float", 1.0, 0.001, 3600.0,
                                  description="steady s to wait for the filter's status of k-1"),
    },
    "audit_recorder": {
        "seed": SEED, "use_sim_time": USE_SIM_TIME,
        "output_dir": Param("str", "", description="bag directory to create"),
        "segment_max_bytes": Param("int", 0, 0, 2**62, read_only=False,
                                   description="new segment past this many bytes (0 = no limit)"),
        "segment_max_seconds": Param("float", 86400.0, 0.0, 1e9, read_only=False,
                                     description="new segment after this many seconds (0 = no limit)"),
        "topics": Param("str_list", [], description="topics to record; empty = discover"),
        "namespace_only": Param("bool", True, read_only=False,
                                description="discover only the namespace (+ global topics)"),
        "hmac_key_file": Param("str", "", description="HMAC key for the hash chain ('' = SHA-256)"),
        "fsync_interval_s": Param("float", 0.5, 0.0, 3600.0,
                                  description="fsync bag + chain at most this far apart"),
        "queue_depth": Param("int", 1000, 1, 1_000_000, description="reader history depth"),
        "coalesce_s": Param("float", 0.005, 0.0, 0.1, read_only=False,
                            description="after taking messages, wait this long before the next take"),
    },
    # read by glyco-guard itself (run_graph, the experiments), not by a node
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

# the safety filter's per-constraint block `<name>: {...}` (one per entry of `constraints`)
CONSTRAINT_BLOCK = {
    "signal": Param("str", "q_glc", description="q_glc | p_g0 | state:<NAME>"),
    "sense": Param("str", "upper", choices=("upper", "lower")),
    "bound": Param("float", 1.67),
    "theta_index": Param("int", 0, 0, 1000),
}
# scenario.events[i] and scenario.sweep (config/theta_sweep.yaml)
EVENT_KEYS = {"parameter": Param("str", "disturbance_scale"), "value": Param("number"),
              "at_sample": Param("int", None, 0), "after_windows": Param("int", None, 0)}
SWEEP_KEYS = {"points": Param("int", 16, 2, 10_000), "theta_max": Param("number", 0.1, 0.0, 1e6),
              "seeds": Param("int", 4, 1, 10_000), "windows": Param("int", 6, 1, 10**6),
              "warmup": Param("int", 96, 0, 10**6)}


def core_trees() -> dict[str, dict]:
    """{node: nested defaults} of the core config dataclasses, as the nodes declare them."""
    from controller_node.p_controller import PControllerConfig
    from margin_adaptor_node.adaptor import AdaptorConfig
    from perfusion_sim.glycosylation import MichaelisMentenG0
    from perfusion_sim.reactor import ReactorConfig
    from perfusion_sim.simulator import UncertaintyConfig
    from safety_filter_node.predictive_filter import FilterConfig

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
