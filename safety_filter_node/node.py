"""ROS 2 node `safety_filter`: the predictive filter between any controller and the plant.

Subscribes `measurement` (sensor_msgs/JointState) and `u_desired` (std_msgs/Float64); publishes
`u_applied` (std_msgs/Float64), a latched `~/status` (diagnostic_msgs/DiagnosticStatus: the audit
record of every sample as named key values) and `/diagnostics` at 1 Hz. The margin is the parameter
`theta` (double, finite, within the read-only `theta_min`/`theta_max`): validated in the on-set
callback, applied in the post-set callback, so every change is on /parameter_events.

Pairing (lockstep): u_desired messages are queued in arrival order and sample k takes the oldest one,
so a controller that answers each measurement once is paired correctly whatever the arrival order of
the two topics; with `wait_for_adaptor` the filter also waits for `margin_adaptor/status` of sample k
(θ settled). Watchdog (steady clock): if u_desired (or the adaptor) is missing for `stale_timeout_s`,
the sample is computed with an invalid u_d, i.e. the certified fallback, never a pass-through. Real
time: computed on each measurement with the latest u_desired if it is fresher than
`stale_timeout_s`; a measurement older than `stale_timeout_s` makes it publish the fallback.
"""
from __future__ import annotations

import sys
import json
import math
import time
from collections import deque
from dataclasses import asdict

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from glyco_guard import diagnostics
from glyco_guard.ros_main import spin_node
from glyco_guard.ros_params import declare, declare_tree, float_descriptor, read_tree
from perfusion_sim.measurement_msg import MeasurementError, from_joint_state
from perfusion_sim.reactor import ReactorConfig, ReactorModel
from safety_filter_node.predictive_filter import FilterConfig, PredictiveFilter

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATUS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)

_SCALARS = {k: v for k, v in FilterConfig().__dict__.items()
            if k not in ("constraints", "glycosylation", "theta_default")}
_REACTOR_DEFAULTS = asdict(ReactorConfig())


def record_values(rec, sample: int) -> dict:
    """The filter's audit record as flat strings (JSON for the lists and dicts)."""
    d = rec.as_dict()
    out = {"sample": sample}
    for key, value in d.items():
        if key == "theta" and len(value) == 1:
            out[key] = value[0]
        elif isinstance(value, (list, dict)):
            out[key] = json.dumps(value)
        else:
            out[key] = value
    return out


class SafetyFilterNode(Node):
    def __init__(self):
        super().__init__("safety_filter")
        for key, default in _SCALARS.items():
            if key not in ("theta_min", "theta_max"):
                declare(self, key, default, ParameterDescriptor(description=f"filter {key}",
                                                                read_only=True))
        declare(self, "theta_min", 0.0, float_descriptor("lowest accepted theta", read_only=True))
        declare(self, "theta_max", 0.2, float_descriptor("highest accepted theta", read_only=True))
        declare(self, "constraints", ["q_glc_max"], ParameterDescriptor(
            description="names of the soft constraints; each has <name>.signal/.upper|.lower/.theta_index",
            read_only=True))
        names = self.get_parameter("constraints").value
        for name in names:
            declare(self, f"{name}.signal", "q_glc", ParameterDescriptor(read_only=True))
            declare(self, f"{name}.sense", "upper", ParameterDescriptor(
                description="upper or lower", read_only=True))
            declare(self, f"{name}.bound", 1.67, ParameterDescriptor(read_only=True))
            declare(self, f"{name}.theta_index", 0, ParameterDescriptor(read_only=True))
        declare_tree(self, _REACTOR_DEFAULTS, "reactor.", description="prediction model (read-only)")
        declare(self, "wait_for_adaptor", False, ParameterDescriptor(
            description="lockstep: wait for margin_adaptor/status of each sample", read_only=True))
        declare(self, "mode", "lockstep", ParameterDescriptor(read_only=True))
        declare(self, "stale_timeout_s", 5.0, float_descriptor(
            "steady-clock seconds before a missing input triggers the fallback", 0.001, 3600.0))
        gp = lambda n: self.get_parameter(n).value  # noqa: E731
        constraints = [{"name": n, "signal": gp(f"{n}.signal"), gp(f"{n}.sense"): gp(f"{n}.bound"),
                        "theta_index": gp(f"{n}.theta_index")} for n in names]
        cfg_dict = {k: gp(k) for k in _SCALARS}
        cfg_dict["constraints"] = constraints
        try:
            cfg = FilterConfig.from_dict(dict(cfg_dict, theta_default=gp("theta_min")))
            theta_default = cfg.theta_min
            # dynamic typing: every rejection (type, NaN, range) goes through our validator and is
            # counted; the accepted range is in theta_min/theta_max (read-only)
            declare(self, "theta", [theta_default] * cfg.n_theta if cfg.n_theta > 1 else theta_default,
                    ParameterDescriptor(description="constraint margin(s) theta, finite, within "
                                        f"[theta_min, theta_max] = [{cfg.theta_min}, {cfg.theta_max}]",
                                        dynamic_typing=True))
            cfg = FilterConfig.from_dict(dict(cfg_dict, theta_default=float(
                np.atleast_1d(gp("theta"))[0])))
            model = ReactorModel(ReactorConfig.from_dict(read_tree(self, "reactor")))
        except ValueError as exc:
            raise SystemExit(f"safety_filter: invalid configuration: {exc}") from None
        self.core = PredictiveFilter(model, cfg)
        self.core.set_theta(gp("theta"))
        self.add_on_set_parameters_callback(self._validate_params)
        self.add_post_set_parameters_callback(self._apply_params)

        self.pub_u = self.create_publisher(Float64, "u_applied", RELIABLE)
        self.pub_status = self.create_publisher(DiagnosticStatus, "~/status", STATUS_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 1)
        self.create_subscription(JointState, "measurement", self._on_measurement, LATCHED)
        self.create_subscription(Float64, "u_desired", self._on_u_desired, RELIABLE)
        self.create_subscription(DiagnosticStatus, "margin_adaptor/status", self._on_adaptor, STATUS_QOS)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0, self._diagnostics, clock=steady)
        self.create_timer(0.05, self._watchdog, clock=steady)

        self.lockstep = gp("mode") == "lockstep"
        self.u_queue: deque = deque()           # (u_d, steady time) in arrival order
        self.current = None                      # decoded measurement awaiting its u_d
        self.current_since = 0.0
        self.last_measurement_time = None
        self.adaptor_sample = -1
        self.last_sample = -1
        self.last_rec = None
        self.counts = {"samples": 0, "modified": 0, "fallbacks": 0, "rejected_inputs": 0,
                       "theta_rejections": 0, "stale": 0}
        self.solve_ms = deque(maxlen=600)
        self.last_event = ""
        self.health = diagnostics.RecentWarnings()
        self.last_u_desired_time = None

    # ------------------------------------------------------------------ theta
    def _validate_params(self, params):
        for p in params:
            if p.name != "theta":
                continue
            if p.type_ not in (Parameter.Type.DOUBLE, Parameter.Type.DOUBLE_ARRAY):
                reason = f"theta: expected a double, got {p.type_.name}"
            else:
                reason = self.core.theta_error(p.value)
            if reason:
                self.counts["theta_rejections"] += 1
                self.health.note()
                self.last_event = f"rejected {reason}"
                self.get_logger().warn(self.last_event)
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _apply_params(self, params):
        for p in params:
            if p.name == "theta":
                self.core.set_theta(p.value)

    # ------------------------------------------------------------------ inputs
    def _on_adaptor(self, msg: DiagnosticStatus):
        for kv in msg.values:
            if kv.key == "sample":
                try:
                    self.adaptor_sample = max(self.adaptor_sample, int(kv.value))
                except ValueError:
                    pass
        self._try_compute()

    def _on_u_desired(self, msg: Float64):
        self.last_u_desired_time = time.monotonic()
        self.u_queue.append((msg.data, self.last_u_desired_time))
        if not self.lockstep:
            while len(self.u_queue) > 1:
                self.u_queue.popleft()
        self._try_compute()

    def _on_measurement(self, msg: JointState):
        try:
            m = from_joint_state(msg)
        except MeasurementError as exc:
            self.counts["rejected_inputs"] += 1
            self.health.note()
            self.last_event = f"unusable measurement: {exc}"
            return
        if m["sample"] <= self.last_sample and m["sample"] >= 0:
            return                                # a repeat (latched) of a sample already done
        if m["invalid"]:
            self.counts["rejected_inputs"] += 1
            self.health.note()
            self.last_event = f"measurement {m['sample']}: non-finite {m['invalid'][:3]}"
        self.current = m
        self.current_since = time.monotonic()
        self.last_measurement_time = self.current_since
        if self.lockstep:
            self._try_compute()
        else:
            self._compute_realtime()

    # ------------------------------------------------------------------ computing
    def _adaptor_ready(self, k: int) -> bool:
        return not self.get_parameter("wait_for_adaptor").value or self.adaptor_sample >= k

    def _try_compute(self):
        if not self.lockstep or self.current is None:
            return
        if self.u_queue and self._adaptor_ready(self.current["sample"]):
            u_d, _ = self.u_queue.popleft()
            self._compute(u_d)

    def _compute_realtime(self):
        fresh = [u for u, t in self.u_queue if time.monotonic() - t <= self.get_parameter(
            "stale_timeout_s").value]
        if not fresh:
            self.counts["stale"] += 1
            self.health.note()
            self.last_event = f"sample {self.current['sample']}: u_desired stale -> fallback"
        self._compute(fresh[-1] if fresh else math.nan, stale=not fresh)

    def _compute(self, u_d: float, stale: bool = False):
        """Filter the current sample; `stale`: u_d is missing (NaN stands in), not a rejected input."""
        m, self.current = self.current, None
        if not stale and not (isinstance(u_d, float) and math.isfinite(u_d) and 0.0 <= u_d <= 1.0):
            self.counts["rejected_inputs"] += 1
            self.health.note()
            self.last_event = f"sample {m['sample']}: invalid u_desired {u_d!r} -> fallback"
        x = m["x"] if not m["invalid"] else np.full_like(m["x"], np.nan)
        rec = self.core.filter(x, u_d)
        u = rec.u_applied if math.isfinite(rec.u_applied) and 0.0 <= rec.u_applied <= 1.0 \
            else self.core.config.fallback_input       # belt and braces: never out of bounds
        self.pub_u.publish(Float64(data=float(u)))
        self.last_sample, self.last_rec = m["sample"], rec
        self.counts["samples"] += 1
        self.counts["modified"] += int(rec.modified)
        self.counts["fallbacks"] += int(rec.fallback != "none")
        if rec.fallback != "none":
            self.health.note()
        self.solve_ms.append(rec.total_ms)
        values = record_values(rec, m["sample"])
        self.pub_status.publish(DiagnosticStatus(
            level=DiagnosticStatus.OK if rec.fallback == "none" else DiagnosticStatus.WARN,
            name=self.get_fully_qualified_name(), hardware_id=self.get_fully_qualified_name(),
            message=f"sample {m['sample']}: " + ("modified" if rec.modified else "unchanged") +
                    ("" if rec.fallback == "none" else f", fallback {rec.fallback}: {rec.failure}"),
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()]))

    def _watchdog(self):
        timeout = self.get_parameter("stale_timeout_s").value
        now = time.monotonic()
        if self.lockstep and self.current is not None and now - self.current_since > timeout:
            self.counts["stale"] += 1
            self.health.note()
            what = "u_desired" if not self.u_queue else "margin_adaptor status"
            self.last_event = f"sample {self.current['sample']}: no {what} for {timeout} s -> fallback"
            self.get_logger().warn(self.last_event)
            if self.u_queue:
                self._compute(self.u_queue.popleft()[0])
            else:
                self._compute(math.nan, stale=True)
        elif not self.lockstep and self.last_measurement_time is not None and \
                now - self.last_measurement_time > timeout:
            self.counts["stale"] += 1
            self.health.note()
            self.last_event = f"measurement stale for {timeout} s -> fallback"
            self.last_measurement_time = now
            self.current = {"sample": self.last_sample, "x": np.full(22, np.nan), "invalid": ["stale"]}
            self._compute(math.nan, stale=True)

    def _diagnostics(self):
        c = self.counts
        # ERROR while the output is the conservative input (no certified plan left)
        level = self.health.level(error=self.last_rec is not None and
                                  self.last_rec.fallback == "conservative")
        ms = np.array(self.solve_ms) if self.solve_ms else np.array([np.nan])
        values = dict(c, sample=self.last_sample, theta=json.dumps(self.core.theta.tolist()),
                      measurement_age_s=diagnostics.age_s(self.last_measurement_time),
                      u_desired_age_s=diagnostics.age_s(self.last_u_desired_time),
                      solve_ms_median=f"{np.median(ms):.3f}", solve_ms_max=f"{np.max(ms):.3f}",
                      last_fallback=self.last_rec.fallback if self.last_rec else "",
                      last_event=self.last_event)
        self.pub_diag.publish(diagnostics.build(
            f"{self.get_name()}: predictive filter", level, f"{c['samples']} samples",
            self.get_fully_qualified_name(), values, self.get_clock().now().to_msg()))


def main(args=None) -> int:
    return spin_node(SafetyFilterNode, args)


if __name__ == "__main__":
    sys.exit(main())
