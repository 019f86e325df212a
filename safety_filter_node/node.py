"""ROS 2 node `safety_filter`: the predictive filter between any controller and the plant.

Subscribes `measurement` (sensor_msgs/JointState, from the plant's publisher only), `u_desired`
(`u_desired_type`: std_msgs/Float64, Float64MultiArray or stamped sensor_msgs/JointState, as the
controller publishes it: answer_msg.py; from the controller's publisher only: `controller_node`,
or '' = the only publisher present when the first one arrives) and `margin_adaptor/status` (from the adaptor only);
publishes `u_applied` (sensor_msgs/JointState: sample k, the input, the rest of the certified plan;
glyco_ros/input_msg.py), a latched `~/status` (diagnostic_msgs/DiagnosticStatus: the audit
record of every sample as named key values) and `/diagnostics` at 1 Hz. The margin is the parameter
`theta` (double, finite, within the read-only `theta_min`/`theta_max`): validated in the on-set
callback, applied in the post-set callback, so every change is on /parameter_events.

Which measurement is answered with which u_desired, and when, is `input_pairing.InputPairing`
(sample indices, never message counts; a u_desired missing for `stale_timeout_s` gives the
certified fallback, never a pass-through). This file translates messages and timers into its calls.
"""
from __future__ import annotations

import sys
import json
import math
import time
from collections import deque
from dataclasses import asdict

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from glyco_ros import diagnostics, qos
from glyco_ros.caller_identity import CallerResolver, setter_rejection
from glyco_ros.pinned_input import ForeignSenders, PinnedSubscription, peer_name
from glyco_ros.ros_main import spin_node, watchdog_period
from glyco_ros import status_msg
from glyco_ros.status_msg import AdaptorStatus, StatusError
from glyco_ros.ros_params import declare, declare_table, declare_tree, read_tree
from glyco_ros import input_msg
from glyco_ros.node_auth import NodeAuth
from glyco_ros.readiness import reader_check, serve_ready, writer_check
from glyco_ros.measurement_msg import MeasurementError, from_joint_state
from safety_filter_node import answer_msg
from safety_filter_node.input_pairing import ACCEPTED, LATE, REPEAT, STALE, InputPairing, PairingConfig
from perfusion_model.reactor import ReactorConfig, ReactorModel
from safety_filter_node.params import (CONSTRAINT_BLOCK, NODE_PARAMS, core_defaults, filter_config_from_params,
                                        initial_theta)
from safety_filter_node.filter_config import FilterConfig
from safety_filter_node.predictive_filter import PredictiveFilter

ANSWER_CLASSES = {answer_msg.FLOAT64: Float64, answer_msg.MULTIARRAY: Float64MultiArray,
                  answer_msg.JOINT_STATE: JointState}

_SCALARS = {k: v for k, v in FilterConfig().__dict__.items()
            if k not in ("constraints", "glycosylation", "theta_default")}
_REACTOR_DEFAULTS = asdict(ReactorConfig())


def msg_stamp(m: dict):
    """The plant time of measurement m as a header stamp (the sample the input answers)."""
    from builtin_interfaces.msg import Time
    ns = int(round(float(m["t_min"]) * 60e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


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


def sent(info, now: float) -> float:
    """When the message was published (its DDS source timestamp) on the steady clock of `now`, or
    `now` if unknown: an answer published before its measurement cannot answer it, whichever of
    the two reached this node first."""
    ns = getattr(info, "source_timestamp_ns", 0) if info is not None else 0
    if not ns:
        return now
    # the two clocks read together: measured from `now` (taken before decoding), the age of a
    # message decoded slowly came out too large, and an answer seemed sent before its measurement
    mono, wall = time.monotonic(), time.time_ns()
    return mono - min(max(0.0, (wall - ns) * 1e-9), 60.0)


def declare_parameters(node: Node) -> FilterConfig:
    """Declare the filter's parameters (FilterConfig's scalars, the table, a block per constraint,
    the prediction model) and build its FilterConfig from them along the in-process loop's path
    (filter_config_from_params, initial_theta). ValueError: an invalid combination."""
    for key, default in _SCALARS.items():
        if key not in ("theta_min", "theta_max"):
            declare(node, key, default, ParameterDescriptor(description=f"filter {key}", read_only=True))
    declare_table(node, NODE_PARAMS, core=core_defaults(), skip=("theta",))
    names = node.get_parameter("constraints").value
    for name in names:
        declare_table(node, {f"{name}.{k}": p for k, p in CONSTRAINT_BLOCK.items()})
    declare_tree(node, _REACTOR_DEFAULTS, "reactor.", description="prediction model (read-only)")
    gp = lambda n: node.get_parameter(n).value  # noqa: E731
    block = {k: gp(k) for k in _SCALARS}
    block.update(theta_min=gp("theta_min"), theta_max=gp("theta_max"), constraints=names)
    block.update({n: {k: gp(f"{n}.{k}") for k in CONSTRAINT_BLOCK} for n in names})
    cfg = filter_config_from_params(block)
    theta_default = initial_theta(block)     # the file's theta (declared next) or theta_min
    # dynamic typing: every rejection (type, NaN, range) goes through our validator and is
    # counted; the accepted range is in theta_min/theta_max (read-only)
    declare(node, "theta", [theta_default] * cfg.n_theta if cfg.n_theta > 1 else theta_default,
            ParameterDescriptor(description="constraint margin(s) theta, finite, within "
                                f"[theta_min, theta_max] = [{cfg.theta_min}, {cfg.theta_max}]",
                                dynamic_typing=True))
    return filter_config_from_params(dict(block, theta=gp("theta")))


class SafetyFilterNode(Node):
    def __init__(self):
        super().__init__("safety_filter")
        try:
            cfg = declare_parameters(self)
            model = ReactorModel(ReactorConfig.from_dict(read_tree(self, "reactor")))
        except ValueError as exc:
            raise SystemExit(f"safety_filter: invalid configuration: {exc}") from None
        gp = lambda n: self.get_parameter(n).value  # noqa: E731
        self.core = PredictiveFilter(model, cfg)
        self.core.set_theta(gp("theta"))
        self.theta_setter = peer_name(self, gp("adaptor_node"))
        self.restart_setter = peer_name(self, gp("supervisor_node"))
        self.theta_foreign: dict[str, int] = {}     # why a set was refused (names the caller) -> count
        self.resolver = CallerResolver(self)
        self.add_on_set_parameters_callback(self._validate_params)
        self.add_post_set_parameters_callback(self._apply_params)

        self.lockstep = gp("mode") == "lockstep"
        self.u_type = answer_msg.full_type(gp("u_desired_type"))
        self.pairing = InputPairing(PairingConfig(
            lockstep=self.lockstep, stale_timeout_s=gp("stale_timeout_s"),
            wait_for_adaptor=gp("wait_for_adaptor"), grace_s=gp("grace_s"), max_ahead=gp("max_ahead"),
            early_window_s=gp("early_window_s"), stamped=answer_msg.is_stamped(self.u_type),
            answer_settle_s=gp("answer_settle_s"), answer_deadline_s=gp("answer_deadline_s")))
        self.last_measurement_time = None
        self.last_sample = -1
        self.last_rec = None
        self.counts = {"samples": 0, "modified": 0, "fallbacks": 0, "rejected_inputs": 0,
                       "theta_rejections": 0, "stale": 0}
        self.foreign = ForeignSenders(self)
        self.auth = NodeAuth(self)
        self.pub_u = self.create_publisher(JointState, "u_applied", qos.writer("u_applied"))
        self.pub_status = self.create_publisher(DiagnosticStatus, "~/status", qos.writer("~/status"))
        self.publish_u, self.publish_status = self.auth.signer(self.pub_u), self.auth.signer(self.pub_status)
        plant, adaptor = peer_name(self, gp("plant_node")), peer_name(self, gp("adaptor_node"))
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", qos.writer("/diagnostics"))
        controller = gp("controller_node")
        self.subs = [
            PinnedSubscription(self, JointState, "measurement", qos.reader("measurement"), self._on_measurement,
                               on_foreign=self._on_foreign, allowed_node=plant,
                               authenticate=self.auth.verifier("measurement", plant)),
            PinnedSubscription(self, ANSWER_CLASSES[self.u_type], "u_desired", qos.reader("u_desired"), self._on_u_desired,
                               on_foreign=self._on_foreign,
                               allowed_node=peer_name(self, controller) if controller else None),
            PinnedSubscription(self, DiagnosticStatus, "margin_adaptor/status", qos.reader("margin_adaptor/status"),
                               self._on_adaptor, on_foreign=self._on_foreign, allowed_node=adaptor,
                               authenticate=self.auth.verifier("margin_adaptor/status", adaptor))]
        # the two volatile hops through this node: the controller's answer in, ours to the plant out
        serve_ready(self, [reader_check(self, self.subs[1].subscription,
                                        peer_name(self, controller) if controller else None),
                           writer_check(self, self.pub_u, peer_name(self, gp("plant_node")))])
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0, self._diagnostics, clock=steady)
        self.poll_s = watchdog_period(gp("stale_timeout_s"))
        self.create_timer(self.poll_s, self._check_due, clock=steady)
        # a settle window or a real-time deadline shorter than the poll: a one-shot timer, armed
        # for the next moment the pairing may decide without a message
        self.wake = self.create_timer(self.poll_s, self._on_wake, clock=steady, autostart=False)
        self.solve_ms = deque(maxlen=600)
        self.last_event = ""
        self.health = diagnostics.RecentWarnings()
        self.last_u_desired_time = None
        self.diag_stamp = diagnostics.SampleStamp(lambda: self.get_clock().now().to_msg(), self.lockstep)

    # ------------------------------------------------------------------ theta
    def _validate_params(self, params):
        for p in params:
            if p.name == "controller_restarts":     # the supervisor respawned the controller
                who = setter_rejection(self, self.resolver, self.restart_setter)
                if who:
                    self.last_event = f"rejected controller_restarts {who}"
                    self.get_logger().warn(self.last_event)
                    return SetParametersResult(successful=False, reason=f"controller_restarts {who}")
                continue
            if p.name != "theta":
                continue
            who = setter_rejection(self, self.resolver, self.theta_setter)
            if who:
                reason = f"theta {who}"
                self.theta_foreign[who] = self.theta_foreign.get(who, 0) + 1
            elif p.type_ not in (Parameter.Type.DOUBLE, Parameter.Type.DOUBLE_ARRAY):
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
            elif p.name == "controller_restarts" and hasattr(self, "subs"):
                self.subs[1].release()      # u_desired: the dead process is never pinned again

    # ------------------------------------------------------------------ inputs
    def _on_foreign(self, msg, info, node_name: str):
        self.foreign(msg, info, node_name)
        self.counts["rejected_inputs"] += 1
        self.health.note()
        self.last_event = self.foreign.last

    def _reject(self, what: str):
        self.counts["rejected_inputs"] += 1
        self.health.note()
        self.last_event = what
        self.get_logger().warn(what)

    def _on_adaptor(self, msg: DiagnosticStatus, info=None):
        try:
            self.pairing.on_adaptor_status(AdaptorStatus.from_msg(msg).sample)
        except StatusError as exc:
            self._reject(str(exc))
        self._check_due()

    def _on_u_desired(self, msg, info=None):
        self.last_u_desired_time = time.monotonic()
        try:
            a = answer_msg.decode(msg, self.u_type)
        except (answer_msg.AnswerError, TypeError, ValueError, OverflowError) as exc:
            self.pairing.on_u_desired(None, self.last_u_desired_time)    # counted invalid, not paired
            self._reject(f"u_desired rejected: {exc}")
            return
        now = self.last_u_desired_time
        verdict = self.pairing.on_u_desired(a.u, now, sample=a.sample, stamp=a.stamp_ns, sent=sent(info, now))
        if verdict == STALE:             # counted in stale_answers; the sample had its decision
            who = f"sample {a.sample}" if a.sample is not None else f"stamp {a.stamp_ns} ns"
            self.last_event = f"stale u_desired dropped: it answers {who}, already decided"
        elif verdict not in (ACCEPTED, LATE, REPEAT):
            self._reject(f"u_desired {a.u!r} rejected ({verdict})")
        self._check_due()

    def _on_measurement(self, msg: JointState, info=None):
        try:
            m = from_joint_state(msg)
        except MeasurementError as exc:
            self._reject(f"unusable measurement: {exc}")
            return
        now = time.monotonic()
        verdict = self.pairing.on_measurement(m["sample"], now, payload=m, sent=sent(info, now),
                                              stamp=answer_msg.stamp_ns(msg.header.stamp))
        if verdict == REPEAT:
            return                                # a latched re-delivery of a sample already done
        if verdict != ACCEPTED:
            self._reject(f"measurement with sample {m['sample']} rejected ({verdict}; last answered "
                         f"{self.pairing.last_answered})")
            return
        if m["invalid"]:
            self._reject(f"measurement {m['sample']}: non-finite {m['invalid'][:3]}")
        self.last_measurement_time = now
        self.diag_stamp.note(msg.header.stamp)
        self._check_due()

    # ------------------------------------------------------------------ computing
    def _check_due(self):
        m = self.pairing.waiting_payload
        d = self.pairing.due(time.monotonic())
        if d is None:
            self._arm()
            return
        if d.reason:
            self.counts["stale"] += 1
            self.health.note()
            self.last_event = f"sample {d.sample}: {d.reason}" + (" -> fallback" if d.stale else "")
            self.get_logger().warn(self.last_event)
        self._compute(m, d.u_d, stale=d.stale, early=d.early)
        self._arm()

    def _arm(self):
        wait = self.pairing.next_deadline(time.monotonic())
        if wait is None or wait >= self.poll_s:
            self.wake.cancel()
            return
        self.wake.timer_period_ns = max(1_000_000, int(wait * 1e9))
        self.wake.reset()

    def _on_wake(self):
        self.wake.cancel()
        self._check_due()

    def _compute(self, m: dict, u_d: float, stale: bool = False, early: bool = False):
        """Filter sample m; `stale`: u_d is missing (NaN stands in), not a rejected input; `early`:
        the answer was published and taken before m (unstamped: maybe the controller's answer to
        the sample before; the record says so per sample)."""
        if not stale and not (isinstance(u_d, float) and math.isfinite(u_d) and 0.0 <= u_d <= 1.0):
            self.counts["rejected_inputs"] += 1
            self.health.note()
            self.last_event = f"sample {m['sample']}: invalid u_desired {u_d!r} -> fallback"
        x = m["x"] if not m["invalid"] else np.full_like(m["x"], np.nan)
        rec = self.core.filter(x, u_d)
        u = rec.u_applied if math.isfinite(rec.u_applied) and 0.0 <= rec.u_applied <= 1.0 \
            else self.core.config.fallback_input       # belt and braces: never out of bounds
        plan = rec.planned[rec.fallback_step + 1:] if rec.fallback_step >= 0 else []
        self.last_sample, self.last_rec = m["sample"], rec
        self.counts["samples"] += 1
        self.counts["modified"] += int(rec.modified)
        self.counts["fallbacks"] += int(rec.fallback != "none")
        if rec.fallback != "none":
            self.health.note()
        self.solve_ms.append(rec.total_ms)
        values = record_values(rec, m["sample"])
        values["answer_arrived_before_measurement"] = early
        self.publish_status(status_msg.to_msg(
            self.get_fully_qualified_name(),
            DiagnosticStatus.OK if rec.fallback == "none" else DiagnosticStatus.WARN,
            f"sample {m['sample']}: " + ("modified" if rec.modified else "unchanged") +
            ("" if rec.fallback == "none" else f", fallback {rec.fallback}: {rec.failure}"), values))
        # the audit record first, then the input: a filter killed between the two leaves a record
        # the plant never acted on (it falls back), never an applied input without its record
        self.publish_u(input_msg.to_joint_state(m["sample"], float(u), plan, msg_stamp(m)))

    def _diagnostics(self):
        c = self.counts
        # ERROR while the output is the conservative input (no certified plan left)
        level = self.health.level(error=self.last_rec is not None and
                                  self.last_rec.fallback == "conservative")
        ms = np.array(self.solve_ms) if self.solve_ms else np.array([np.nan])
        pc, uc = self.pairing.counts, self.pairing.u_counts
        values = dict(c, sample=self.last_sample, theta=json.dumps(self.core.theta.tolist()),
                      measurements_rejected=pc["foreign"] + pc["invalid"] + pc["ahead"],
                      measurements_superseded=pc["superseded"], u_desired_late=uc["late"],
                      u_desired_type=self.u_type, answers=self.pairing.answers,
                      answers_per_sample=f"{self.pairing.answers_per_sample:.3f}",
                      stale_answers=self.pairing.stale_answers,
                      samples_without_answer=self.pairing.samples_without_answer,
                      foreign_publishers=self.foreign.describe(),
                      rejected_unauthenticated=sum(s.unauthenticated for s in self.subs),
                      auth=self.auth.describe,
                      theta_foreign_setters="; ".join(f"{k} x{n}" for k, n in self.theta_foreign.items()),
                      measurement_age_s=diagnostics.age_s(self.last_measurement_time),
                      u_desired_age_s=diagnostics.age_s(self.last_u_desired_time),
                      solve_ms_median=f"{np.median(ms):.3f}", solve_ms_max=f"{np.max(ms):.3f}",
                      last_fallback=self.last_rec.fallback if self.last_rec else "",
                      last_event=self.last_event)
        self.pub_diag.publish(diagnostics.build(
            f"{self.get_name()}: predictive filter", level, f"{c['samples']} samples",
            self.get_fully_qualified_name(), values, self.diag_stamp()))


def main(args=None) -> int:
    return spin_node(SafetyFilterNode, args)


if __name__ == "__main__":
    sys.exit(main())
