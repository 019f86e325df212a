"""Build the in-process closed loop of a scenario from the very parameter blocks the nodes read."""
from __future__ import annotations

import json


from glyco_guard.loop.closed_loop import ClosedLoop, Event, build_controller
from margin_adaptor_node.adaptor import Adaptor, AdaptorConfig
from perfusion_model.reactor import ReactorConfig, ReactorModel
from perfusion_sim.params import COMPILE_STEP, build_plant
from safety_filter_node.params import filter_config_from_params, initial_theta
from safety_filter_node.predictive_filter import PredictiveFilter

from glyco_guard.params.param_schema import NODE_EXTRAS  # noqa: E402

ADAPTOR_NODE_ONLY = set(NODE_EXTRAS["margin_adaptor"])   # what the node declares beyond its core


_MODELS: dict[str, ReactorModel] = {}


def reactor_model(reactor: dict | None) -> ReactorModel:
    """One ReactorModel per reactor block and process (~0.5 s to build; read-only once built, so the
    runs of an experiment or a campaign task share it, as the plant and the filter of one run do)."""
    key = json.dumps(reactor or {}, sort_keys=True, default=str)
    if key not in _MODELS:
        _MODELS[key] = ReactorModel(ReactorConfig.from_dict(reactor))
    return _MODELS[key]


def adaptor_config(cfg: dict) -> AdaptorConfig:
    block = {k: v for k, v in cfg["margin_adaptor"].items() if k not in ADAPTOR_NODE_ONLY}
    return AdaptorConfig.from_dict(block)


def build_loop(cfg: dict, seed: int, *, use_filter: bool | None = None, use_adaptor: bool | None = None,
               theta: float | None = None, model: ReactorModel | None = None,
               uncertainty_overrides: dict | None = None, filter_overrides: dict | None = None,
               oracle: bool = False, compile_plant: bool | None = None) -> ClosedLoop:
    """Plant + controller (+ filter) (+ adaptor) + scenario events, as `glyco-guard run` wires them.

    filter_overrides: FilterConfig fields on top of the safety_filter block; oracle: the filter
    predicts with the plant's true current mismatch (disturbance_estimate "oracle", ceiling only);
    compile_plant: the plant's RK4 step compiled (`PerfusionSimulator.compile_step`, same numbers,
    faster; default perfusion_sim.params.COMPILE_STEP)."""
    sc = cfg["scenario"]
    use_filter = sc.get("filter", True) if use_filter is None else use_filter
    use_adaptor = use_filter and (sc.get("adaptor", True) if use_adaptor is None else use_adaptor)
    plant_p = cfg["perfusion_sim"]
    model = model or reactor_model(plant_p.get("reactor"))
    plant = build_plant(plant_p, seed, model=model, uncertainty_overrides=uncertainty_overrides)
    if COMPILE_STEP if compile_plant is None else compile_plant:
        plant.compile_step()
    controller = build_controller(cfg["controller"], seed)
    fparams = dict(cfg["safety_filter"], **(filter_overrides or {}))
    if oracle:
        fparams["disturbance_estimate"] = "oracle"
    fcfg = filter_config_from_params(fparams)
    filt = PredictiveFilter(model, fcfg) if use_filter else None
    acfg = adaptor_config(cfg)
    adaptor = Adaptor(acfg) if use_adaptor else None
    if theta is None:
        theta = sc.get("theta", initial_theta(cfg["safety_filter"]))
    if filt is not None:
        filt.set_theta(theta)
    events = [Event.from_dict(e, f"scenario.events[{i}]") for i, e in enumerate(sc.get("events") or [])]
    return ClosedLoop(plant, controller, filt, adaptor, theta=theta, cost_config=acfg.cost,
                      events=events, mismatch_source=plant.current_mismatch if oracle and filt else None)
