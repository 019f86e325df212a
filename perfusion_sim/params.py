"""The plant node's parameters beyond its core dataclasses (one table, read by the node and the config
check) and the plant built from its parameter block: one path for the node and the in-process loop."""
from __future__ import annotations

import os

from perfusion_model.operating_point import U_NOMINAL
from glyco_ros.graph_topics import SUPERVISOR
from glyco_ros.input_gate import FALLBACK_PARAMS, gate_defaults
from glyco_ros.param_table import MODE, USE_SIM_TIME, Param
from perfusion_model.reactor import ReactorConfig, ReactorModel
from perfusion_sim.simulator import PerfusionSimulator, UncertaintyConfig

# GLYCO_GUARD_COMPILE_PLANT=0 keeps the plant's RK4 step on the CasADi VM (for comparisons); the
# node and the in-process loops read it alike
COMPILE_STEP = os.environ.get("GLYCO_GUARD_COMPILE_PLANT", "1") != "0"

NODE_PARAMS = {
    "seed": Param("int", 0, 0, 2**31 - 1, description="seed of every plant uncertainty"),
    "use_sim_time": USE_SIM_TIME, "mode": MODE,
    "u_initial": Param("float", U_NOMINAL, 0.0, 1.0, description="start at the steady state of this u"),
    "disturbance_scale": Param("float", 1.0, 0.0, 10.0, read_only=False,
                               description="scales every uncertainty from the next sample on"),
    "time_scale": Param("float", 1.0, 1e-6, 1e6, description="realtime: wall seconds per plant second"),
    "samples": Param("int", 0, 0, 10**9, description="stop stepping after this many samples (0 = never)"),
    "step_timeout_s": Param("float", 4.0, 0.01, 3600.0, read_only=False,
                            description="lockstep: wall seconds to wait for u_applied before the step "
                                        "is missed"),
    **FALLBACK_PARAMS,     # the input gate's FallbackPolicy: its defaults (CORE) and ranges
    "filter_node": Param("str", "safety_filter",
                         description="node whose u_applied is applied (name in this namespace)"),
    "supervisor_node": Param("str", SUPERVISOR,
                             description="node whose scenario/tick is accepted"),
    "publish_clock": Param("bool", True,
                           description="lockstep: publish /clock (t_k at each step, and between steps "
                                       "every clock_period_s) for nodes on sim time; `glyco-guard run` "
                                       "turns it off when none of its nodes is (each /clock woke them all)"),
    "clock_period_s": Param("float", 0.01, 0.0, 10.0,
                            description="lockstep: while waiting between steps, /clock advances at "
                                        "wall rate from t_k (below t_k+1), published this often, so "
                                        "a controller's sim-time timers run (0 = /clock only at steps)"),
    "wait_for_tick": Param("bool", False, description="lockstep: also wait for scenario/tick k before stepping"),
    "autostart": Param("bool", False, description="start stepping without a ~/start call"),
    "first_sample": Param("int", 0, 0, 10**9,
                          description="start at this sample index (a resumed run without a recorded "
                                      "state: the plant restarts at its initial state, its disturbances "
                                      "replayed to this sample)"),
    "resume_file": Param("str", "",
                         description="a resumed run: restart from this recorded sample "
                                     "(perfusion_sim/resume_point.py; '' = from first_sample)"),
}


def core_defaults() -> dict:
    """The CORE defaults of the table: the input gate's FallbackPolicy."""
    return gate_defaults()


def build_plant(params: dict, seed: int, model: ReactorModel | None = None,
                uncertainty_overrides: dict | None = None, u_initial: float | None = None
                ) -> PerfusionSimulator:
    """A plant from the `perfusion_sim` parameter block (the node's YAML)."""
    unc = dict(params.get("uncertainty", {}))
    unc.update(uncertainty_overrides or {})
    return PerfusionSimulator(
        reactor=ReactorConfig.from_dict(params.get("reactor")),
        uncertainty=UncertaintyConfig.from_dict(unc),
        glycosylation=params.get("glycosylation"), seed=seed,
        u_initial=params.get("u_initial", NODE_PARAMS["u_initial"].default) if u_initial is None else u_initial, model=model)
