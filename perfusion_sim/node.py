"""ROS 2 node `perfusion_sim`: the plant simulator at 5-min samples (thin wrapper of PerfusionSimulator).

Publishes (relative names): `measurement` (sensor_msgs/JointState, named entries, stamped in sim
time), `q_glc` and `p_g0` (std_msgs/Float64, for generic controllers), `/clock` in lockstep (if
`publish_clock`: only a node on sim time needs it), and
`/diagnostics` at 1 Hz. Subscribes `u_applied` (sensor_msgs/JointState: the sample it answers, the
input, the filter's certified plan; glyco_ros/input_msg.py) from the safety filter's publisher
only, and `scenario/tick` (sensor_msgs/JointState `sample` k: the scenario executor has applied the
events due at k; glyco_ros/tick_msg.py) from the supervisor's only. Both must authenticate under
the run's key (glyco_ros/message_auth.py) before their writer is pinned; the measurement is signed. What is applied is decided by `input_gate.PlantInputGate`: the filter's
answer to the current sample, once; else the bounded fallback (`missed_step_policy`: plan | hold |
safe). Every rejected message is counted by reason and, if foreign, reported with its sender.

Lockstep (`mode: lockstep`): after `~/start` (std_srvs/Trigger) the node publishes sample k and
steps once the filter's answer to k and (with `wait_for_tick`) tick k are in; at `step_timeout_s`
of wall time it steps anyway — with the answer if it is in (a late tick), else with the fallback
(a missed step). Real time (`mode: realtime`): a steady timer steps every 5 min x `time_scale` with
the answer to the current sample if it is in, else the fallback; it starts with the filter's first
answer (or `step_timeout_s` after sample 0). Watchdogs run on the steady clock.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict

from builtin_interfaces.msg import Time
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64
from std_srvs.srv import Trigger
from diagnostic_msgs.msg import DiagnosticArray

from glyco_ros import diagnostics, qos
from glyco_ros.pinned_input import ForeignSenders, PinnedSubscription, peer_name
from glyco_ros.ros_main import StartRefused, spin_node
from glyco_ros.ros_params import declare_table, declare_tree, read_tree
from perfusion_sim.params import COMPILE_STEP, NODE_PARAMS, build_plant, core_defaults
from glyco_ros import input_msg, tick_msg
from glyco_ros.node_auth import NodeAuth
from glyco_ros.input_gate import ACCEPTED, FallbackPolicy, PlantInputGate
from glyco_ros.measurement_msg import to_joint_state
from perfusion_model.glycosylation import MichaelisMentenG0
from perfusion_model.reactor import ReactorConfig
from perfusion_sim.resume_point import ResumePointError, read_resume_point
from perfusion_sim.simulator import SAMPLE_MINUTES, UncertaintyConfig
from sensor_msgs.msg import JointState


# parameter defaults are the cores' dataclass defaults (one definition)
_REACTOR_DEFAULTS = asdict(ReactorConfig())
_UNCERTAINTY_DEFAULTS = {k: v for k, v in asdict(UncertaintyConfig()).items() if k != "disturbance_scale"}
_GLYCO_DEFAULTS = {"model": "michaelis_menten", **asdict(MichaelisMentenG0())}


def sim_time_msg(t_min: float) -> Time:
    ns = int(round(t_min * 60e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class PerfusionSimNode(Node):
    def __init__(self):
        super().__init__("perfusion_sim")
        declare_table(self, NODE_PARAMS, core=core_defaults())
        declare_tree(self, _REACTOR_DEFAULTS, "reactor.", description="reactor constant (read-only)")
        declare_tree(self, _UNCERTAINTY_DEFAULTS, "uncertainty.",
                     description="uncertainty magnitude (read-only)")
        declare_tree(self, _GLYCO_DEFAULTS, "glycosylation.", description="glycosylation map (read-only)")

        gp = lambda name: self.get_parameter(name).value  # noqa: E731
        self.mode = gp("mode")
        try:
            policy = FallbackPolicy(gp("missed_step_policy"), gp("hold_max_samples"), gp("safe_input"))
        except ValueError as exc:
            raise SystemExit(f"perfusion_sim: parameter {exc}") from None
        params = {"reactor": read_tree(self, "reactor"), "glycosylation": read_tree(self, "glycosylation"),
                  "uncertainty": dict(read_tree(self, "uncertainty"),
                                      disturbance_scale=gp("disturbance_scale")),
                  "u_initial": gp("u_initial")}
        try:
            self.sim = build_plant(params, seed=gp("seed"))
            # the RK4 step compiled to C: bit-identical to the CasADi VM's, or not swapped
            self.step_compiled = COMPILE_STEP and self.sim.compile_step()
        except ValueError as exc:
            raise SystemExit(f"perfusion_sim: invalid configuration: {exc}") from None
        self.resume_source = None      # a resumed run's first measurement repeats the recorded one
        self.resumed_from = self._resume(gp("resume_file"), gp("first_sample"))
        self.add_on_set_parameters_callback(self._validate_params)
        self.add_post_set_parameters_callback(self._apply_params)

        self.auth = NodeAuth(self)
        self.pub_meas = self.create_publisher(JointState, "measurement", qos.writer("measurement"))
        self.publish_meas = self.auth.signer(self.pub_meas)
        self.pub_q = self.create_publisher(Float64, "q_glc", qos.writer("q_glc"))
        self.pub_p = self.create_publisher(Float64, "p_g0", qos.writer("p_g0"))
        lock_clock = self.mode == "lockstep" and gp("publish_clock")
        self.pub_clock = self.create_publisher(ClockMsg, "/clock", qos.writer("/clock")) if lock_clock else None
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", qos.writer("/diagnostics"))
        self.foreign = ForeignSenders(self)
        filter_node, supervisor = peer_name(self, gp("filter_node")), peer_name(self, gp("supervisor_node"))
        self.sub_u = PinnedSubscription(self, JointState, "u_applied", qos.reader("u_applied"), self._on_u_applied,
                                        on_foreign=self._on_foreign, allowed_node=filter_node,
                                        authenticate=self.auth.verifier("u_applied", filter_node))
        self.sub_tick = PinnedSubscription(self, JointState, "scenario/tick", qos.reader("scenario/tick"), self._on_tick,
                                           on_foreign=self._on_foreign, allowed_node=supervisor,
                                           authenticate=self.auth.verifier("scenario/tick", supervisor))
        self.create_service(Trigger, "~/start", self._on_start)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)

        self.samples_limit = gp("samples")
        self.started = False
        self.waiting_since = None        # steady time when sample k was published
        self.t_k_ns = 0                  # sim time of sample k (/clock between steps counts from it)
        self.gate = PlantInputGate(policy, u_initial=self.sim.u_prev)
        self.tick = -1
        self.counts = {"samples": 0, "missed_steps": 0, "rejected_inputs": 0, "late_ticks": 0}
        self.last_reason = ""
        self.step_ms = 0.0
        self.health = diagnostics.RecentWarnings()
        self.last_u_time = None
        self.step_timer = None
        if self.mode == "lockstep":
            self.create_timer(0.05, self._deadline_check, clock=steady)
            if self.pub_clock is not None and gp("clock_period_s") > 0:
                self.create_timer(gp("clock_period_s"), self._advance_clock, clock=steady)
        else:
            period = SAMPLE_MINUTES * 60.0 * gp("time_scale")
            self.step_timer = self.create_timer(period, self._realtime_step, clock=steady)
            self.step_timer.cancel()        # the clock starts with the first answer (_start_clock)
            self.clock_started = False
            self.create_timer(0.05, self._start_clock_if_overdue, clock=steady)
        if gp("autostart"):
            self._begin()

    def _resume(self, resume_file: str, first_sample: int) -> str:
        """A resumed run: restart at the recorded sample (state, input, generator replayed), and
        refuse a record this plant would not have made (another seed or configuration)."""
        if not resume_file:
            if first_sample:       # no recorded state: the initial state, the disturbances replayed
                self.sim.restore(first_sample, self.sim.x, self.sim.u_prev)
                return f"sample {first_sample} (initial state, no recorded state)"
            return ""
        try:
            point = read_resume_point(resume_file)
            if first_sample not in (0, point.sample):
                raise ResumePointError(f"plant resume file {resume_file}: field sample: "
                                       f"{point.sample}, but first_sample is {first_sample}")
            m = self.sim.restore(point.sample, point.x, point.u_applied, point.scale_of)
        except (ResumePointError, ValueError) as exc:
            raise StartRefused(f"perfusion_sim: {exc}") from None
        for name, mine, recorded in (("p_g0", m.p_g0, point.p_g0), ("q_glc", m.q_glc, point.q_glc)):
            if mine != recorded:
                raise StartRefused(f"perfusion_sim: plant resume file {resume_file}: field {name}: "
                                   f"recorded {recorded!r}, this plant makes {mine!r} at sample "
                                   f"{point.sample} (another seed or configuration?)")
        self.resume_source = point.input_source
        self.get_logger().info(f"resumed at sample {point.sample} from {point.source or resume_file}")
        return f"sample {point.sample} of {point.source or resume_file}"

    # ------------------------------------------------------------------ parameters
    def _validate_params(self, params):
        for p in params:
            if p.name == "disturbance_scale":
                if p.type_.name != "DOUBLE" or not math.isfinite(p.value) or p.value < 0:
                    return SetParametersResult(successful=False,
                                               reason=f"disturbance_scale: must be a finite double >= 0, got {p.value!r}")
        return SetParametersResult(successful=True)

    def _apply_params(self, params):
        for p in params:
            if p.name == "disturbance_scale":
                self.sim.set_disturbance_scale(p.value)
                self.get_logger().info(f"disturbance_scale = {p.value} from sample {self.sim.k + 1}")

    # ------------------------------------------------------------------ inputs
    def _on_start(self, request, response):
        if not self.started:
            self._begin()
        response.success, response.message = True, f"stepping from sample {self.sim.k}"
        return response

    def _on_foreign(self, msg, info, node_name: str):
        self.foreign(msg, info, node_name)
        self.counts["rejected_inputs"] += 1
        self.health.note()
        self.last_reason = self.foreign.last

    def _on_tick(self, msg: JointState, info=None):
        try:
            k = tick_msg.from_joint_state(msg)
        except tick_msg.TickError as exc:
            self.counts["rejected_inputs"] += 1
            self.health.note()
            self.last_reason = f"rejected scenario/tick: {exc}"
            return
        if k == self.sim.k and self._waiting():
            self.tick = k
            self._try_advance()
        elif k != self.tick:
            self.counts["late_ticks"] += 1

    def _on_u_applied(self, msg: JointState, info=None):
        try:
            sample, u, plan = input_msg.from_joint_state(msg)
        except input_msg.InputMessageError as exc:
            sample, u, plan, why = math.nan, math.nan, [], str(exc)
        else:
            why = ""
        verdict = self.gate.offer(sample, u, plan)
        if verdict == "not_waiting" and self._done():
            return                  # the filter's answer to the final measurement: nothing to step
        if verdict != ACCEPTED:
            self.counts["rejected_inputs"] += 1
            self.health.note()
            self.last_reason = f"rejected u_applied for sample {sample} ({verdict}" + \
                (f": {why})" if why else f"; waiting for {self.gate.sample})")
            self.get_logger().warn(self.last_reason)
            return
        self.last_u_time = time.monotonic()
        if self.step_timer is not None and not self.clock_started:
            self._start_clock()
        self._try_advance()

    # ------------------------------------------------------------------ stepping
    def _begin(self):
        self.started = True
        self._publish(self.sim.measure(), self.resume_source)

    def _start_clock(self):
        """Real time: the step clock starts when the filter's first answer is in (a loaded host may
        take longer than one period to bring a new controller's first answer: sample 0 then fell
        back), and the first step comes a full period after it."""
        self.clock_started = True
        self.step_timer.reset()

    def _start_clock_if_overdue(self):
        """...or `step_timeout_s` after sample 0 without one: the plant's fallback steps it then."""
        if self.started and not self.clock_started and \
                time.monotonic() - self.waiting_since > self.get_parameter("step_timeout_s").value:
            self._start_clock()
            self._step("no u_applied before the plant's first step")

    def _publish(self, m, source: str | None):
        stamp = sim_time_msg(m.t_min)
        self.t_k_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
        if self.pub_clock is not None:
            self.pub_clock.publish(ClockMsg(clock=stamp))
        self.publish_meas(to_joint_state(m, self.sim.disturbance_scale, stamp, source))
        self.pub_q.publish(Float64(data=m.q_glc))
        self.pub_p.publish(Float64(data=m.p_g0))
        if self._done():
            self.gate.close()
        else:
            self.gate.open(m.k)
        self.waiting_since = time.monotonic()

    def _step(self, why: str = ""):
        a = self.gate.decide()
        if a.source != "certified":
            self.counts["missed_steps"] += 1
            self.health.note()
            self.last_reason = f"no certified input for sample {a.sample}" + (f" ({why})" if why else "") \
                + f": applied {a.u} ({a.source}, {a.fallback_samples} sample(s) without one)"
            self.get_logger().warn(self.last_reason)
        t0 = time.perf_counter()
        m = self.sim.step(a.u)
        self.step_ms = (time.perf_counter() - t0) * 1e3
        self.counts["samples"] += 1
        self._publish(m, a.source)

    def _done(self) -> bool:
        return self.samples_limit > 0 and self.sim.k >= self.samples_limit

    def _waiting(self) -> bool:
        return self.mode == "lockstep" and self.started and not self._done() \
            and self.waiting_since is not None

    def _tick_ready(self) -> bool:
        return not self.get_parameter("wait_for_tick").value or self.tick >= self.sim.k

    def _try_advance(self):
        """Lockstep: step as soon as the filter's answer (and the tick) for the current sample are in."""
        if self._waiting() and self.gate.has_input and self._tick_ready():
            self._step()

    def _deadline_check(self):
        if self._waiting() and \
                time.monotonic() - self.waiting_since > self.get_parameter("step_timeout_s").value:
            if self.gate.has_input:                  # the tick is late: the input is certified
                self.counts["late_ticks"] += 1
                self._step()
            else:
                self._step("no u_applied in time")

    def _advance_clock(self):
        """Lockstep, while waiting for sample k's answer: /clock = t_k + the wall time waited, capped
        1 ns below t_k+1, so a controller on sim time sees its timers fire (a frozen clock froze
        them: issue #25). Measurement stamps stay t_k; the next step publishes t_k+1 exactly."""
        if not self._waiting():
            return
        waited = int((time.monotonic() - self.waiting_since) * 1e9)
        t = self.t_k_ns + min(waited, int(SAMPLE_MINUTES * 60e9) - 1)
        self.pub_clock.publish(ClockMsg(clock=Time(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)))

    def _realtime_step(self):
        if self.started and not self._done():
            self._step("no u_applied before the plant's step")

    # ------------------------------------------------------------------ diagnostics
    def _publish_diagnostics(self):
        age = time.monotonic() - self.waiting_since if self.waiting_since else float("nan")
        level = self.health.level()
        g = self.gate.counts
        values = dict(self.counts, sample=self.sim.k, mode=self.mode, started=self.started,
                      inputs_certified=g["certified"], fallback_plan=g["plan"],
                      fallback_hold=g["hold"], fallback_safe=g["safe"],
                      rejected_foreign=self.foreign.total,
                      rejected_unauthenticated=self.sub_u.unauthenticated + self.sub_tick.unauthenticated,
                      auth=self.auth.describe,
                      rejected_late=g["late"], rejected_ahead=g["ahead"],
                      rejected_duplicate=g["duplicate"], rejected_invalid=g["invalid"],
                      foreign_publishers=self.foreign.describe(),
                      done=self._done(), disturbance_scale=self.sim.disturbance_scale,
                      waiting_for_input_s=f"{age:.3f}", u_applied_age_s=diagnostics.age_s(self.last_u_time),
                      step_ms=f"{self.step_ms:.3f}", step_compiled=self.step_compiled,
                      last_event=self.last_reason)
        msg = "stepping" if self.started and not self._done() else ("done" if self._done() else "waiting for start")
        self.pub_diag.publish(diagnostics.build(f"{self.get_name()}: plant", level, msg,
                                                self.get_fully_qualified_name(), values,
                                                self._diagnostics_stamp()))

    def _diagnostics_stamp(self) -> Time:
        """Lockstep: the plant time of the current sample (as the other nodes stamp theirs,
        glyco_ros.diagnostics.SampleStamp); real time: the wall clock."""
        if self.mode == "lockstep":
            return Time(sec=self.t_k_ns // 1_000_000_000, nanosec=self.t_k_ns % 1_000_000_000)
        return self.get_clock().now().to_msg()


def main(args=None) -> int:
    return spin_node(PerfusionSimNode, args)


if __name__ == "__main__":
    sys.exit(main())
