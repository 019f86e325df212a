"""ROS 2 node that stands in for the plant: a real bioreactor's DCS over OPC UA (plant_gateway/opcua_link.py).

Named `perfusion_sim` by default (in the run's namespace), so the filter's plant pin, the recorder
and the run's readiness work unchanged. Publishes what the simulator plant publishes: `measurement`
(sensor_msgs/JointState, glyco_ros/measurement_msg.py, signed), `q_glc`, `p_g0`, `/diagnostics`.
Subscribes `u_applied` from the filter only (and `scenario/tick` from the supervisor: counted, the
DCS owns time). Real-time semantics: the DCS steps; each new DCS sample k becomes measurement k,
and the input written for k is decided by the plant's own rules (glyco_ros/input_gate.py): the
filter's answer to k, once, written at once; else at `setpoint_deadline` of the period the bounded
fallback (the filter's certified plan, hold, or the safe input).

An invalid sample (plant_gateway/quality.py) is published marked invalid (the rejected entries and
q_glc, p_g0 NaN: the filter refuses it, so the fallback for k is written; the record still holds
what the plant applied before it), never on q_glc/p_g0, and the rejection is counted by reason and
named in diagnostics. The OPC UA client runs its own asyncio loop in a thread; its callbacks
only queue and wake this node's executor (a guard condition), so no ROS callback waits on the network.
"""
from __future__ import annotations

import math
import queue
import sys
import time
from types import SimpleNamespace

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from glyco_ros import diagnostics, input_msg
from glyco_ros.input_gate import ACCEPTED, FallbackPolicy, PlantInputGate
from glyco_ros.measurement_msg import INPUT_SOURCES, to_joint_state
from glyco_ros.node_auth import NodeAuth
from glyco_ros.pinned_input import ForeignSenders, PinnedSubscription, peer_name
from glyco_ros.ros_main import StartRefused, spin_node
from glyco_ros.ros_params import declare_table
from perfusion_model.reactor import STATE_NAMES
from plant_gateway import tag_map as tag_map_mod
from plant_gateway.opcua_link import PlantLink, PlantLinkRefused
from plant_gateway.params import NODE_PARAMS, core_defaults
from plant_gateway.quality import SampleCheck

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
INPUT_READER = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
SAMPLE_S = 300.0      # a plant sample: 5 min


def _ranges(ks: list) -> str:
    """Samples in ascending order as "a-b" runs ("10-12,40-40"): a diagnostics value stays short."""
    runs: list = []
    for k in ks:
        if runs and k == runs[-1][1] + 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    return ",".join(f"{a}-{b}" for a, b in runs)


def sim_time_msg(t_min: float) -> Time:
    ns = int(round(t_min * 60e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class PlantGatewayNode(Node):
    def __init__(self):
        super().__init__("perfusion_sim")
        declare_table(self, NODE_PARAMS, core=core_defaults())
        gp = lambda name: self.get_parameter(name).value  # noqa: E731
        if gp("mode") != "realtime":
            raise StartRefused("plant_gateway: mode must be realtime (the DCS steps the plant in real "
                               f"time; lockstep cannot pause a reactor), got {gp('mode')!r}")
        try:
            self.tags = tag_map_mod.load(gp("tag_map"))
            policy = FallbackPolicy(gp("missed_step_policy"), gp("hold_max_samples"), gp("safe_input"))
        except (tag_map_mod.TagMapError, ValueError) as exc:
            raise StartRefused(f"plant_gateway: {exc}") from None
        log = self.get_logger()
        if self.tags.security.insecure:
            if not gp("allow_insecure"):
                raise StartRefused(f"plant_gateway: {self.tags.path}: security.policy None: the session "
                                   "would be unsigned and unencrypted; refused without allow_insecure")
            for _ in range(3):
                log.error("OPC UA SECURITY POLICY NONE: setpoints and measurements travel unsigned "
                          f"and unencrypted to {self.tags.endpoint} (allow_insecure is set)")
        self.read_only = gp("read_only")
        if self.read_only:
            log.warning("READ-ONLY dry run: no setpoint and no heartbeat is written to the DCS")
        self.period_s = SAMPLE_S * gp("time_scale")
        self.deadline_s = self.period_s * gp("setpoint_deadline")
        self.samples_limit = gp("samples")
        self.first_wait_s = gp("step_timeout_s")
        self.check = SampleCheck(self.tags.tags, self.tags.future_tolerance_s)
        self.gate = PlantInputGate(policy)
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.wake = self.create_guard_condition(self._drain)
        self._setup_ros(gp)
        self.started, self.pending, self.opened_at, self.current = False, None, None, None
        self.sources: dict = {}          # sample -> source of the input written for it
        self.outage: list = []           # (first, last) DCS samples stepped unseen (link outages)
        self.unreported: list = []       # invalid samples whose report of the input before is unusable
        self.counts = {"samples": 0, "samples_invalid": 0, "missed_steps": 0, "rejected_inputs": 0,
                       "ticks": 0, "answers_after_write": 0, "writes_ok": 0, "writes_refused": 0, "writes_failed": 0,
                       "link_losses": 0, "reads_failed": 0, "outage_samples": 0}
        self.last_reason, self.link_state = "", "connecting"
        self.round_trip_ms = float("nan")
        self.health = diagnostics.RecentWarnings()
        self.link = PlantLink(self.tags, self._on_sample, self._on_event, read_only=self.read_only,
                              connect_timeout_s=gp("connect_timeout_s"))
        try:
            self.link.start()
        except PlantLinkRefused as exc:
            self.link.stop()
            raise StartRefused(f"plant_gateway: {exc}") from None
        log.info(f"connected to {self.tags.endpoint}: {self.link.security_mode}"
                 + (f", server certificate SHA-256 {self.link.server_fingerprint}"
                    if self.link.server_fingerprint else ""))
        self._drain()
        if gp("autostart"):
            self._begin()

    def _setup_ros(self, gp) -> None:
        self.auth = NodeAuth(self)
        self.pub_meas = self.create_publisher(JointState, "measurement", LATCHED)
        self.publish_meas = self.auth.signer(self.pub_meas)
        self.pub_q = self.create_publisher(Float64, "q_glc", LATCHED)
        self.pub_p = self.create_publisher(Float64, "p_g0", LATCHED)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 1)
        self.foreign = ForeignSenders(self)
        filter_node, supervisor = peer_name(self, gp("filter_node")), peer_name(self, gp("supervisor_node"))
        self.sub_u = PinnedSubscription(self, JointState, "u_applied", INPUT_READER, self._on_u_applied,
                                        on_foreign=self._on_foreign, allowed_node=filter_node,
                                        authenticate=self.auth.verifier("u_applied", filter_node))
        self.sub_tick = PinnedSubscription(self, JointState, "scenario/tick", INPUT_READER, self._on_tick,
                                           on_foreign=self._on_foreign, allowed_node=supervisor,
                                           authenticate=self.auth.verifier("scenario/tick", supervisor))
        self.create_service(Trigger, "~/start", self._on_start)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.create_timer(min(0.05, self.period_s / 20), self._deadline_check, clock=steady)

    # ------------------------------------------------------------------ from the OPC UA thread
    def _on_sample(self, k, readings, t0) -> None:
        self.events.put(("sample", (k, readings, t0)))
        self.wake.trigger()

    def _on_event(self, kind, text) -> None:
        self.events.put((kind, text))
        self.wake.trigger()

    def _drain(self) -> None:
        while True:
            try:
                kind, data = self.events.get_nowait()
            except queue.Empty:
                return
            if kind == "sample":
                self.pending = data
                if self.started:
                    self._take_sample()
            else:
                self._link_event(kind, data)

    def _link_event(self, kind: str, text: str) -> None:
        log = self.get_logger()
        if kind == "connected":
            self.link_state = "connected"
            log.info(f"OPC UA link up: {text}")
        elif kind == "write_ok":
            self.counts["writes_ok"] += 1
            k = int(text.split()[0])
            if self.current is not None and self.current[0] == k:
                self.round_trip_ms = (time.monotonic() - self.current[1]) * 1e3
        elif kind in ("lost", "refused"):
            self.counts["link_losses"] += kind == "lost"
            self.link_state = f"down ({text})"
            self._warn(f"OPC UA link {kind}: {text}")
        elif kind in ("write_refused", "write_failed", "read_failed"):
            self.counts[kind.replace("write_", "writes_").replace("read_failed", "reads_failed")] += 1
            self._warn(f"OPC UA {kind.replace('_', ' ')}: {text}")
        elif kind == "write_skipped":
            log.debug(text)

    def _warn(self, text: str) -> None:
        self.health.note()
        self.last_reason = text
        self.get_logger().warn(text)

    # ------------------------------------------------------------------ samples
    def _on_start(self, request, response):
        if not self.started:
            self._begin()
        response.success, response.message = True, "following the DCS's samples"
        return response

    def _begin(self) -> None:
        self.started = True
        if self.pending is not None:
            self._take_sample()

    def _take_sample(self) -> None:
        k, readings, t0 = self.pending
        self.pending = None
        if self.current is not None and k <= self.current[0]:
            return
        if self.current is not None and k > self.current[0] + 1:
            self._name_outage(self.current[0] + 1, k, readings)
        if self.gate.sample is not None:       # the previous sample had neither answer nor deadline
            self._decide_and_write("the next sample arrived first")
        if self._done():
            return
        values, rejections = self.check.judge(k, readings)
        first = self.current is None
        self.current = (k, t0)
        if rejections:
            self.counts["samples_invalid"] += 1
            self._warn(self.check.last)
            self._publish_invalid(k, values)
        else:
            self._publish(k, values)
        self.counts["samples"] += not first     # as the simulator plant's: the samples stepped
        if self.samples_limit > 0 and k >= self.samples_limit:
            self.gate.close()      # the final measurement: nothing to write for it
        else:
            self.gate.open(k)
        # the deadline counts from the sample's arrival; the first one published (perhaps buffered
        # before ~/start) waits from now as long as the plant's first step waits for a first answer
        self.opened_at = t0 if not first else \
            time.monotonic() + max(0.0, self.first_wait_s - self.deadline_s)

    def _name_outage(self, a: int, b: int, readings: dict) -> None:
        """The DCS stepped samples a..b-1 while this gateway heard nothing (it sees the jump in
        `sample`): they ran on the DCS's own rules, not under supervision. Named and counted (the
        run's record excuses exactly these, as an outage: glyco_guard/run/record_check.py)."""
        self.outage.append((a, b - 1))
        self.counts["outage_samples"] += b - a
        src = readings.get("input_source")
        src = getattr(src, "value", src)
        said = INPUT_SOURCES[int(src)] if isinstance(src, (int, float)) and math.isfinite(src) \
            and 0 <= src < len(INPUT_SOURCES) else "?"
        self._warn(f"plant link outage: the DCS stepped sample(s) {a}-{b - 1} ({b - a}) without the "
                   f"graph (not under supervision); back at sample {b}, the DCS reports its input for "
                   f"sample {b - 1} as {said}")

    def _publish_invalid(self, k: int, good: dict) -> None:
        """Sample k marked invalid: the rejected entries and q_glc, p_g0 non-finite, so the filter
        refuses it (its fallback applies) while the record still holds what the plant applied at
        k-1 (unless that report is itself rejected: then it claims nothing, and k is named in
        `input_unreported`); nothing on q_glc/p_g0 (a generic controller would take a NaN for a value)."""
        v = {t.entry: good.get(t.entry, math.nan) for t in self.tags.tags}
        v.update(q_glc=math.nan, p_g0=math.nan)
        if not math.isfinite(v["t_min"]):
            v["t_min"] = k * SAMPLE_S / 60.0          # the stamp: the sample's nominal time
        claim = "u_applied" in good and "input_source" in good
        if not claim:       # the DCS's report of its input at k-1 unusable: no claim, named
            v["u_applied"] = math.nan
            self.unreported.append(k)
        self._publish(k, v, topics=False, claim=claim)

    def _publish(self, k: int, v: dict, topics: bool = True, claim: bool = True) -> None:
        source = self.sources.get(k - 1) if claim else None
        reported = v.get("input_source")       # the DCS's own word: a hold or its local law wins
        if claim and reported is not None and math.isfinite(reported) and reported == int(reported) and 0 <= reported < len(INPUT_SOURCES) \
                and INPUT_SOURCES[int(reported)] in ("hold", "safe"):
            source = INPUT_SOURCES[int(reported)]
        m = SimpleNamespace(k=k, t_min=v["t_min"], q_glc=v["q_glc"], p_g0=v["p_g0"],
                            q_glc_nominal=v["q_glc_nominal"], p_g0_true=v["p_g0_true"], mu=v["mu"],
                            u_applied=v["u_applied"], delay_min=v["delay_min"],
                            x=[v[f"x.{s}"] for s in STATE_NAMES])
        self.publish_meas(to_joint_state(m, v["disturbance_scale"], sim_time_msg(m.t_min),
                                         source if source in INPUT_SOURCES else None))
        if topics:
            self.pub_q.publish(Float64(data=m.q_glc))
            self.pub_p.publish(Float64(data=m.p_g0))

    def _current_k(self) -> int:
        return self.current[0] if self.current is not None else -1

    def _done(self) -> bool:
        return self.samples_limit > 0 and self._current_k() >= self.samples_limit

    # ------------------------------------------------------------------ inputs
    def _on_foreign(self, msg, info, node_name: str):
        self.foreign(msg, info, node_name)
        self.counts["rejected_inputs"] += 1
        self.health.note()
        self.last_reason = self.foreign.last

    def _on_tick(self, msg, info=None):
        self.counts["ticks"] += 1

    def _on_u_applied(self, msg: JointState, info=None):
        try:
            sample, u, plan = input_msg.from_joint_state(msg)
        except input_msg.InputMessageError as exc:
            sample, u, plan, why = math.nan, math.nan, [], str(exc)
        else:
            why = ""
        verdict = self.gate.offer(sample, u, plan)
        if verdict == "not_waiting" and (self._done() or sample == self._current_k()):
            self.counts["answers_after_write"] += not self._done()
            return      # the final measurement's answer, or k's after its input was written
        if verdict != ACCEPTED:
            self.counts["rejected_inputs"] += 1
            self._warn(f"rejected u_applied for sample {sample} ({verdict}"
                       + (f": {why})" if why else f"; waiting for {self.gate.sample})"))
            return
        self._decide_and_write()

    def _deadline_check(self) -> None:
        if self.gate.sample is not None and self.opened_at is not None and \
                time.monotonic() - self.opened_at > self.deadline_s:
            self._decide_and_write("no certified u_applied by the setpoint deadline")

    def _decide_and_write(self, why: str = "") -> None:
        a = self.gate.decide()
        self.sources[a.sample] = a.source
        self.sources.pop(a.sample - 2, None)
        if a.source != "certified":
            self.counts["missed_steps"] += 1
            self._warn(f"no certified input for sample {a.sample} ({why}): writing {a.u} "
                       f"({a.source}, {a.fallback_samples} sample(s) without one)")
        self.link.write(a.sample, a.u)

    # ------------------------------------------------------------------ diagnostics
    def _publish_diagnostics(self):
        g, lk = self.gate.counts, self.link.counts
        values = dict(self.counts, sample=self._current_k(), mode="realtime",
                      plant="opcua", endpoint=self.tags.endpoint, security=self.link.security_mode,
                      server_certificate_sha256=self.link.server_fingerprint, link=self.link_state,
                      read_only=self.read_only, connects=lk["connects"], started=self.started,
                      inputs_certified=g["certified"], fallback_plan=g["plan"],
                      fallback_hold=g["hold"], fallback_safe=g["safe"],
                      rejected_late=g["late"], rejected_ahead=g["ahead"],
                      rejected_duplicate=g["duplicate"], rejected_invalid=g["invalid"],
                      rejected_foreign=self.foreign.total, auth=self.auth.describe,
                      rejected_unauthenticated=self.sub_u.unauthenticated + self.sub_tick.unauthenticated,
                      round_trip_ms=f"{self.round_trip_ms:.3f}", done=self._done(),
                      last_event=self.last_reason,
                      outage_ranges=",".join(f"{a}-{b}" for a, b in self.outage),
                      input_unreported=_ranges(self.unreported),
                      **{f"invalid_{r}": n for r, n in self.check.counts.items()})
        msg = "done" if self._done() else (f"following the DCS ({self.link_state})" if self.started
                                          else "waiting for start")
        self.pub_diag.publish(diagnostics.build(f"{self.get_name()}: plant (OPC UA gateway)",
                                                self.health.level(), msg,
                                                self.get_fully_qualified_name(), values,
                                                self.get_clock().now().to_msg()))

    def destroy_node(self):
        link = getattr(self, "link", None)
        if link is not None:
            link.stop()
        return super().destroy_node()


def main(args=None) -> int:
    return spin_node(PlantGatewayNode, args)


if __name__ == "__main__":
    sys.exit(main())
