"""The plant node's parameters beyond its core dataclasses (one table, read by the node and the config
check) and the plant built from its parameter block: one path for the node and the in-process loop."""
from __future__ import annotations

from glyco_ros.param_table import MODE, SEED, USE_SIM_TIME, Param
from perfusion_model.reactor import ReactorConfig, ReactorModel
from perfusion_sim.simulator import PerfusionSimulator, UncertaintyConfig

NODE_PARAMS = {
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
}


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
