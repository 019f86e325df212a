"""ROS 2 node `perfusion_sim`: the plant simulator at 5-min samples (thin wrapper of PerfusionSimulator).

Publishes (relative names): `measurement` (sensor_msgs/JointState, named entries, stamped in sim
time), `q_glc` and `p_g0` (std_msgs/Float64, for generic controllers), `/clock` in lockstep, and
`/diagnostics` at 1 Hz. Subscribes `u_applied` (std_msgs/Float64) and, in lockstep, `scenario/tick`
(std_msgs/Int64: the scenario executor has applied the events due at sample k).

Lockstep (`mode: lockstep`): after `~/start` (std_srvs/Trigger) the node publishes sample k and
advances only when u_applied for k arrived (the first one after the measurement was published) and,
with `wait_for_tick`, tick k; if `step_timeout_s` of wall time passes first, or u_applied is invalid,
the step is missed: the plant applies `missed_step_policy` (hold the last applied input, or
`safe_input`), counts and reports it. Real time (`mode: realtime`): a steady timer steps every
5 min x `time_scale` with the latest valid u_applied. Watchdogs run on the steady clock.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict

from builtin_interfaces.msg import Time
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64, Int64
from std_srvs.srv import Trigger
from diagnostic_msgs.msg import DiagnosticArray

from glyco_guard import diagnostics
from glyco_guard.ros_main import spin_node
from glyco_guard.ros_params import declare, declare_tree, float_descriptor, int_descriptor, read_tree
from glyco_guard.closed_loop import build_plant
from perfusion_sim.measurement_msg import to_joint_state
from perfusion_sim.glycosylation import MichaelisMentenG0
from perfusion_sim.reactor import ReactorConfig
from perfusion_sim.simulator import SAMPLE_MINUTES, UncertaintyConfig
from sensor_msgs.msg import JointState

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)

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
        declare(self, "seed", 0, ParameterDescriptor(description="seed of every plant uncertainty",
                                                     read_only=True))
        declare(self, "u_initial", 0.857, float_descriptor("start at the steady state of this u",
                                                           0.0, 1.0, read_only=True))
        declare_tree(self, _REACTOR_DEFAULTS, "reactor.", description="reactor constant (read-only)")
        declare_tree(self, _UNCERTAINTY_DEFAULTS, "uncertainty.",
                     description="uncertainty magnitude (read-only)")
        declare_tree(self, _GLYCO_DEFAULTS, "glycosylation.", description="glycosylation map (read-only)")
        declare(self, "disturbance_scale", 1.0,
                float_descriptor("scales every uncertainty from the next sample on", 0.0, 10.0))
        declare(self, "mode", "lockstep", ParameterDescriptor(
            description="lockstep (sim time, waits for u_applied) or realtime", read_only=True))
        declare(self, "time_scale", 1.0, float_descriptor(
            "realtime: wall seconds per plant second", 1e-6, 1e6, read_only=True))
        declare(self, "samples", 0, int_descriptor("stop stepping after this many samples (0 = never)",
                                                   0, 10**9, read_only=True))
        declare(self, "step_timeout_s", 5.0, float_descriptor(
            "lockstep: wall seconds to wait for u_applied before the step is missed", 0.01, 3600.0))
        declare(self, "missed_step_policy", "hold", ParameterDescriptor(
            description="hold (last applied input) or safe (safe_input)", read_only=True))
        declare(self, "safe_input", 1.0, float_descriptor("input for the safe policy", 0.0, 1.0, True))
        declare(self, "wait_for_tick", False, ParameterDescriptor(
            description="lockstep: also wait for scenario/tick k before stepping", read_only=True))
        declare(self, "autostart", False, ParameterDescriptor(
            description="start stepping without a ~/start call", read_only=True))

        gp = lambda name: self.get_parameter(name).value  # noqa: E731
        self.mode = gp("mode")
        if self.mode not in ("lockstep", "realtime"):
            raise SystemExit(f"perfusion_sim: parameter 'mode': must be lockstep or realtime, got {self.mode!r}")
        if gp("missed_step_policy") not in ("hold", "safe"):
            raise SystemExit("perfusion_sim: parameter 'missed_step_policy': must be hold or safe")
        params = {"reactor": read_tree(self, "reactor"), "glycosylation": read_tree(self, "glycosylation"),
                  "uncertainty": dict(read_tree(self, "uncertainty"),
                                      disturbance_scale=gp("disturbance_scale")),
                  "u_initial": gp("u_initial")}
        try:
            self.sim = build_plant(params, seed=gp("seed"))
        except ValueError as exc:
            raise SystemExit(f"perfusion_sim: invalid configuration: {exc}") from None
        self.add_on_set_parameters_callback(self._validate_params)
        self.add_post_set_parameters_callback(self._apply_params)

        self.pub_meas = self.create_publisher(JointState, "measurement", LATCHED)
        self.pub_q = self.create_publisher(Float64, "q_glc", LATCHED)
        self.pub_p = self.create_publisher(Float64, "p_g0", LATCHED)
        self.pub_clock = self.create_publisher(ClockMsg, "/clock", 10) if self.mode == "lockstep" else None
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 1)
        self.create_subscription(Float64, "u_applied", self._on_u_applied, RELIABLE)
        self.create_subscription(Int64, "scenario/tick", self._on_tick, RELIABLE)
        self.create_service(Trigger, "~/start", self._on_start)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)

        self.samples_limit = gp("samples")
        self.started = False
        self.waiting_since = None        # steady time when sample k was published
        self.pending_u = None
        self.tick = -1
        self.latest_u = self.sim.u_prev
        self.counts = {"samples": 0, "missed_steps": 0, "rejected_inputs": 0}
        self.last_reason = ""
        self.step_ms = 0.0
        self.health = diagnostics.RecentWarnings()
        self.last_u_time = None
        if self.mode == "lockstep":
            self.create_timer(0.05, self._deadline_check, clock=steady)
        else:
            period = SAMPLE_MINUTES * 60.0 * gp("time_scale")
            self.create_timer(period, self._realtime_step, clock=steady)
        if gp("autostart"):
            self._begin()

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

    def _on_tick(self, msg: Int64):
        self.tick = max(self.tick, msg.data)
        self._try_advance()

    def _on_u_applied(self, msg: Float64):
        u = msg.data
        if not (math.isfinite(u) and 0.0 <= u <= 1.0):
            self.counts["rejected_inputs"] += 1
            self.health.note()
            self.last_reason = f"rejected u_applied {u!r} (must be finite in [0, 1])"
            self.get_logger().warn(self.last_reason)
            if self.mode == "lockstep" and self.waiting_since is not None and self.pending_u is None:
                self.pending_u = "invalid"
                self._try_advance()
            return
        self.latest_u = u
        self.last_u_time = time.monotonic()
        if self.mode == "lockstep" and self.waiting_since is not None and self.pending_u is None:
            self.pending_u = u
            self._try_advance()

    # ------------------------------------------------------------------ stepping
    def _begin(self):
        self.started = True
        self._publish(self.sim.measure())

    def _publish(self, m):
        stamp = sim_time_msg(m.t_min)
        if self.pub_clock is not None:
            self.pub_clock.publish(ClockMsg(clock=stamp))
        self.pub_meas.publish(to_joint_state(m, self.sim.disturbance_scale, stamp))
        self.pub_q.publish(Float64(data=m.q_glc))
        self.pub_p.publish(Float64(data=m.p_g0))
        self.pending_u = None
        self.waiting_since = time.monotonic()

    def _fallback_input(self) -> float:
        return self.sim.u_prev if self.get_parameter("missed_step_policy").value == "hold" \
            else self.get_parameter("safe_input").value

    def _advance(self, u: float):
        t0 = time.perf_counter()
        m = self.sim.step(u)
        self.step_ms = (time.perf_counter() - t0) * 1e3
        self.counts["samples"] += 1
        self._publish(m)

    def _done(self) -> bool:
        return self.samples_limit > 0 and self.sim.k >= self.samples_limit

    def _waiting(self) -> bool:
        return self.mode == "lockstep" and self.started and not self._done() \
            and self.waiting_since is not None

    def _tick_ready(self) -> bool:
        return not self.get_parameter("wait_for_tick").value or self.tick >= self.sim.k

    def _try_advance(self):
        """Lockstep: step as soon as u_applied (and the tick) for the current sample are in."""
        if not self._waiting() or self.pending_u is None or not self._tick_ready():
            return
        if self.pending_u == "invalid":
            self._miss(self.sim.k, "invalid u_applied")
        else:
            self._advance(self.pending_u)

    def _deadline_check(self):
        if self._waiting() and \
                time.monotonic() - self.waiting_since > self.get_parameter("step_timeout_s").value:
            self._miss(self.sim.k, "no u_applied" if self.pending_u is None else "no scenario tick")

    def _miss(self, k: int, why: str):
        self.counts["missed_steps"] += 1
        self.health.note()
        u = self._fallback_input()
        self.last_reason = f"missed step at sample {k}: {why}; applied {u} " \
                           f"({self.get_parameter('missed_step_policy').value})"
        self.get_logger().warn(self.last_reason)
        self._advance(u)

    def _realtime_step(self):
        if self.started and not self._done():
            self._advance(self.latest_u)

    # ------------------------------------------------------------------ diagnostics
    def _publish_diagnostics(self):
        age = time.monotonic() - self.waiting_since if self.waiting_since else float("nan")
        level = self.health.level()
        values = dict(self.counts, sample=self.sim.k, mode=self.mode, started=self.started,
                      done=self._done(), disturbance_scale=self.sim.disturbance_scale,
                      waiting_for_input_s=f"{age:.3f}", u_applied_age_s=diagnostics.age_s(self.last_u_time),
                      step_ms=f"{self.step_ms:.3f}",
                      last_event=self.last_reason)
        msg = "stepping" if self.started and not self._done() else ("done" if self._done() else "waiting for start")
        self.pub_diag.publish(diagnostics.build(f"{self.get_name()}: plant", level, msg,
                                                self.get_fully_qualified_name(), values,
                                                self.get_clock().now().to_msg()))


def main(args=None) -> int:
    return spin_node(PerfusionSimNode, args)


if __name__ == "__main__":
    sys.exit(main())
