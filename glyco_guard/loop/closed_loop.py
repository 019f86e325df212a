"""The in-process closed loop: the same core objects the ROS 2 nodes wrap, in the same order.

Order of one sample k (the ROS lockstep graph reproduces it exactly, see docs/ros_graph.md):
  1. the plant's measurement m_k is available (k = 0: the initial state);
  2. for k >= 1 the violation cost L_k = cost(m_k) is told to the adaptor, attributed to the θ the
     filter used for u_{k-1} (the input that produced m_k), with that same filter answer's mismatch
     estimate (mean |m̂ − 1|, the monitor's optional signal); if the adaptor's standing request
     differs from the θ in force, it is sent to the filter, which validates it; accepted, it is in
     force from sample k on;
  3. scenario events due at k are applied (e.g. disturbance_scale after monitor window 10);
  4. the controller computes u_d,k from m_k; the filter returns u_k (or u_d,k without a filter);
  5. the plant advances one 5-min sample with u_k and returns m_{k+1}.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from glyco_guard.params.scenario_events import Event, due_events
from controller_node.p_controller import PController, PControllerConfig
from margin_adaptor_node.monitor import mismatch_deviation
from margin_adaptor_node.violation_cost import CostConfig, violation_cost
from perfusion_sim.simulator import PerfusionSimulator


@dataclass
class Trajectory:
    """Per-sample arrays of a run (index k = sample whose input is u[k], measured afterwards)."""

    k: list = field(default_factory=list)
    t_min: list = field(default_factory=list)
    u_desired: list = field(default_factory=list)
    u_applied: list = field(default_factory=list)
    theta: list = field(default_factory=list)
    q_glc: list = field(default_factory=list)         # measured after the sample
    p_g0: list = field(default_factory=list)
    q_glc_nominal: list = field(default_factory=list)
    p_g0_true: list = field(default_factory=list)
    cost: list = field(default_factory=list)
    modified: list = field(default_factory=list)
    fallback: list = field(default_factory=list)
    solve_ms: list = field(default_factory=list)
    phase: list = field(default_factory=list)
    disturbance_scale: list = field(default_factory=list)
    mismatch_deviation: list = field(default_factory=list)   # mean |m − 1| the filter predicted with (NaN: none)

    def arrays(self) -> dict:
        return {k: np.asarray(v) for k, v in self.__dict__.items()}


class ClosedLoop:
    """Plant + controller (+ filter) (+ adaptor) stepping in the documented order."""

    def __init__(self, plant: PerfusionSimulator, controller: PController, safety_filter=None,
                 adaptor=None, theta: float | None = None, cost_config: CostConfig | None = None,
                 events: list[Event] | None = None, mismatch_source=None):
        self.plant = plant
        self.mismatch_source = mismatch_source   # callable -> m for an "oracle" filter (ceiling)
        self.controller = controller
        self.filter = safety_filter
        self.adaptor = adaptor
        if theta is None:   # the filter's own start (safety_filter_node.params.initial_theta)
            theta = float(np.ravel(safety_filter.theta)[0]) if safety_filter is not None else 0.0
        self.theta = float(theta)
        self.cost_config = cost_config or CostConfig()
        self.events = list(events or [])
        self.measurement = plant.measure()
        self.theta_last_used = self.theta
        self.deviation_last = float("nan")   # mismatch_deviation of the filter's last answer
        self.trajectory = Trajectory()
        self.theta_rejections = 0

    def _tell_adaptor(self) -> None:
        """Tell L_k (k >= 1), then put the adaptor's standing request in force if it is not."""
        if self.adaptor is None:
            return
        if self.plant.k >= 1:
            cost = violation_cost(self.measurement.q_glc, self.measurement.p_g0, self.cost_config)
            self.adaptor.tell(cost, self.theta_last_used, signal=self.deviation_last)
        request = float(np.ravel(self.adaptor.theta_request)[0])
        if request == self.theta:
            return
        try:
            if self.filter is not None:
                self.filter.set_theta(request)
            self.theta = request
        except ValueError:
            self.theta_rejections += 1

    def _fire_events(self) -> None:
        windows = self.adaptor.counts["windows"] if self.adaptor is not None else 0
        for ev in due_events(self.events, self.plant.k, windows):
            self.plant.set_disturbance_scale(ev.value)

    def step(self) -> None:
        self._tell_adaptor()
        self._fire_events()
        m = self.measurement
        u_d = self.controller.compute(m.p_g0)
        if self.filter is not None:
            if self.mismatch_source is not None:
                rec = self.filter.filter(m.x, u_d, self.theta, mismatch=self.mismatch_source())
            else:
                rec = self.filter.filter(m.x, u_d, self.theta)
            u, modified, fallback, solve_ms = rec.u_applied, rec.modified, rec.fallback, rec.solve_ms
            deviation = mismatch_deviation(rec.mismatch)
        else:
            u, modified, fallback, solve_ms, deviation = u_d, False, None, 0.0, float("nan")
        self.theta_last_used = self.theta
        self.deviation_last = deviation
        self.measurement = nxt = self.plant.step(u)
        tr = self.trajectory
        tr.k.append(m.k)
        tr.t_min.append(nxt.t_min)
        tr.u_desired.append(u_d)
        tr.u_applied.append(u)
        tr.theta.append(self.theta)
        tr.q_glc.append(nxt.q_glc)
        tr.p_g0.append(nxt.p_g0)
        tr.q_glc_nominal.append(nxt.q_glc_nominal)
        tr.p_g0_true.append(nxt.p_g0_true)
        tr.cost.append(violation_cost(nxt.q_glc, nxt.p_g0, self.cost_config))
        tr.modified.append(bool(modified))
        tr.fallback.append(fallback or "")
        tr.solve_ms.append(solve_ms)
        tr.phase.append(self.adaptor.status().get("phase", "") if self.adaptor is not None else "")
        tr.disturbance_scale.append(self.plant.disturbance_scale)
        tr.mismatch_deviation.append(deviation)

    def run(self, samples: int, progress=None) -> Trajectory:
        t0 = time.perf_counter()
        for i in range(samples):
            self.step()
            if progress is not None and ((i + 1) % 100 == 0 or i + 1 == samples):
                progress(i + 1, samples, self, time.perf_counter() - t0)
        return self.trajectory


def build_controller(params: dict, seed: int, **overrides) -> PController:
    cfg = {k: v for k, v in params.items() if k in PControllerConfig.__dataclass_fields__}
    cfg.update(overrides)
    return PController(PControllerConfig.from_dict(cfg), seed=seed)
