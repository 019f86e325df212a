"""ROS 2 node `margin_adaptor`: FDSA margin learning + cost monitor (thin wrapper of `Adaptor`).

Per sample k >= 1 it computes the violation cost from `measurement` k and attributes it to the θ the
filter reports having used for sample k-1 (`safety_filter/status`), never to the θ it asked for (with
`monitor.signal: mismatch`, that same status's `mismatch` gives the monitor its signal). A new
θ goes to the filter only through the filter's own parameter service (asynchronous client; a
rejection is logged, counted, reported and retried with exponential backoff in samples). After each
sample it publishes its latched `~/status` (diagnostic_msgs/DiagnosticStatus, named key values:
sample, phase, j, theta, J_plus, J_minus, J_star, J_monitor, S_star, S_monitor, counts); in lockstep the filter waits
for that sample's status, so θ is settled before the filter computes u_k (docs/ros_graph.md).

Which sample is accounted next and with which θ is `sequencer.AdaptorSequencer`: measurements only
from the plant's publisher and statuses only from the filter's; a filter status that does not come
within `status_timeout_s` makes the cost unattributed (told as NaN: counted, in no mean) instead of
stalling the loop; a restarted node resumes after the last sample its state file holds.
"""
from __future__ import annotations

import sys
import json
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from sensor_msgs.msg import JointState

from glyco_ros import diagnostics, qos
from glyco_ros.node_auth import NodeAuth
from glyco_ros.pinned_input import ForeignSenders, PinnedSubscription, peer_name
from glyco_ros.ros_main import StartRefused, spin_node, watchdog_period
from glyco_ros import status_msg
from glyco_ros.status_msg import FilterStatus, StatusError
from glyco_ros.ros_params import declare_table, declare_tree, read_tree
from margin_adaptor_node.params import NODE_PARAMS
from margin_adaptor_node.adaptor import Adaptor, AdaptorConfig, StateFileError
from margin_adaptor_node.monitor import mismatch_deviation
from margin_adaptor_node.sequencer import AdaptorSequencer
from margin_adaptor_node.theta_request import ThetaRequest
from margin_adaptor_node.violation_cost import violation_cost
from glyco_ros.measurement_msg import MeasurementError, from_joint_state


def _ros_tree(cfg: AdaptorConfig) -> dict:
    """The adaptor config as ROS-declarable leaves (None and tuples are not parameter types)."""
    tree = cfg.to_dict()
    for section in tree.values():
        if isinstance(section, dict):
            for key, value in list(section.items()):
                if isinstance(value, list):
                    section[key] = [float(v) for v in value]
    return tree


class MarginAdaptorNode(Node):
    def __init__(self):
        super().__init__("margin_adaptor")
        declare_tree(self, _ros_tree(AdaptorConfig()), "", description="adaptor configuration")
        declare_table(self, NODE_PARAMS)
        tree = {k: read_tree(self, k) for k in ("fdsa", "monitor", "cost")}
        tree.update(settle_samples=self.get_parameter("settle_samples").value,
                    theta_tolerance=self.get_parameter("theta_tolerance").value)
        try:
            cfg = AdaptorConfig.from_dict(tree)
            path = self.get_parameter("state_path").value or None
            self.core = Adaptor(cfg, path)
        except StateFileError as exc:      # the same file again after a restart: do not respawn
            raise StartRefused(f"margin_adaptor: {exc}") from None
        except OSError as exc:             # a fresh state file cannot be created (read-only folder)
            raise StartRefused(f"margin_adaptor: cannot write its state file: {exc}") from None
        except ValueError as exc:
            raise SystemExit(f"margin_adaptor: {exc}") from None
        self.cost_config = cfg.cost
        self.watches_mismatch = cfg.monitor.signal == "mismatch"
        self.client = AsyncParameterClient(self, self.get_parameter("filter_node").value)
        self.auth = NodeAuth(self)
        self.pub_status = self.create_publisher(DiagnosticStatus, "~/status", qos.writer("~/status"))
        self.publish_status = self.auth.signer(self.pub_status)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", qos.writer("/diagnostics"))
        gp = lambda n: self.get_parameter(n).value  # noqa: E731
        self.sequencer = AdaptorSequencer(gp("status_timeout_s"), resume_after=self.core.last_sample)
        if self.core.last_sample >= 0:
            self.get_logger().info(f"resumed from {path} after sample {self.core.last_sample}")
        self.foreign = ForeignSenders(self)
        plant, filter_node = peer_name(self, gp("plant_node")), peer_name(self, gp("filter_node"))
        self.subs = [
            PinnedSubscription(self, JointState, "measurement", qos.reader("measurement"), self._on_measurement,
                               on_foreign=self._on_foreign, allowed_node=plant,
                               authenticate=self.auth.verifier("measurement", plant)),
            PinnedSubscription(self, DiagnosticStatus, f"{gp('filter_node')}/status", qos.reader("status"),
                               self._on_filter_status, on_foreign=self._on_foreign,
                               allowed_node=filter_node,
                               authenticate=self.auth.verifier(f"{gp('filter_node')}/status",
                                                               filter_node))]
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0, self._diagnostics, clock=steady)
        self.create_timer(watchdog_period(gp("status_timeout_s")), self._tick, clock=steady)

        self.done_sample = self.core.last_sample
        self.persistence_errors = 0
        self.request = ThetaRequest()             # the standing θ request: when, retries, in force
        self.pending_future = None                # its parameter-service call, once sent
        self.bad_measurements = 0
        self.last_reason = ""
        self.health = diagnostics.RecentWarnings()
        self.last_measurement_time = None
        self.diag_stamp = diagnostics.SampleStamp(lambda: self.get_clock().now().to_msg(),
                                                  gp("mode") == "lockstep")
        if self.core.last_sample >= 0:
            # resumed: the status of the last sample it accounted, again (latched) - it may have died
            # before publishing it, and the filter and the supervisor wait for it in lockstep
            self._finish(self.core.last_sample)

    # ------------------------------------------------------------------ inputs
    def _on_foreign(self, msg, info, node_name: str):
        self.foreign(msg, info, node_name)
        self.bad_measurements += 1
        self.health.note()
        self.last_reason = self.foreign.last

    def _on_filter_status(self, msg: DiagnosticStatus, info=None):
        try:
            st = FilterStatus.from_msg(msg)
            sample, theta, why = st.sample, st.theta, ""
            signal = mismatch_deviation(st.mismatch) if self.watches_mismatch else None
        except StatusError as exc:
            sample, theta, why, signal = None, None, str(exc), None
        if not self.sequencer.on_filter_status(sample, theta, signal=signal):
            self.bad_measurements += 1
            self.last_reason = f"unusable filter status ({why or f'sample {sample}, theta {theta}'})"
            return
        self._process()

    def _on_measurement(self, msg: JointState, info=None):
        self.last_measurement_time = time.monotonic()
        try:
            m = from_joint_state(msg)
        except MeasurementError as exc:
            self.bad_measurements += 1
            self.health.note()
            self.last_reason = f"unusable measurement: {exc}"
            return
        verdict = self.sequencer.on_measurement(m["sample"], m, time.monotonic())
        if verdict == "accepted":
            self.diag_stamp.note(msg.header.stamp)
        if verdict not in ("accepted", "repeat"):
            self.bad_measurements += 1
            self.health.note()
            self.last_reason = f"measurement with sample {m['sample']} rejected ({verdict})"
            self.get_logger().warn(self.last_reason)
        self._process()

    def _tick(self):
        self._check_pending()
        self._process()

    # ------------------------------------------------------------------ per sample
    def _process(self):
        """Handle the next sample once both its measurement and the θ that produced it are known
        (or the sequencer gave up waiting for the θ)."""
        while self.request.pending is None:
            due = self.sequencer.next(time.monotonic())
            if due is None:
                return
            k, m = due.sample, due.payload
            if due.reason:
                self.health.note()
                self.last_reason = f"sample {k}: {due.reason}; cost told unattributed"
                self.get_logger().warn(self.last_reason)
            if k >= 1:
                in_force = self.request.in_force
                if due.theta_prev is None:
                    self._tell(float("nan"), in_force if in_force is not None else float("nan"), k)
                elif m["invalid"]:
                    self.bad_measurements += 1
                    self.health.note()
                    self.last_reason = f"sample {k}: non-finite {m['invalid'][:3]}; cost not counted"
                    cost = float("nan")
                else:
                    cost = violation_cost(m["q_glc"], m["p_g0"], self.cost_config)
                if due.theta_prev is not None:
                    self.request.in_force = due.theta_prev
                    self._tell(cost, due.theta_prev, k, due.signal_prev)
            # the standing request goes to the filter whenever it is not in force (k = 0: always,
            # the filter's start value is not known yet); a rejected one is retried with backoff
            wanted = float(self.core.theta_request)
            if self.request.due(k, wanted):
                self._send(k, wanted)
                return
            self._finish(k)

    def _tell(self, cost: float, theta, k: int, signal: float | None = None) -> None:
        """Tell the core; a state file that cannot be written (disk full, read-only) must not stop
        the learning: the state stays in memory, the error is counted and the node reports ERROR
        (a restart would then resume from the last state that did reach the disk)."""
        try:
            self.core.tell(cost, theta, sample=k, signal=signal)
        except OSError as exc:
            self.persistence_errors += 1
            self.last_reason = f"sample {k}: cannot persist the adaptor state: {exc}"
            if self.persistence_errors == 1:
                self.get_logger().error(self.last_reason)

    def _send(self, k: int, theta: float):
        """Ask the filter for θ; sent once its parameter service is discovered (a request sent
        before that would be lost), answered or timed out by `_check_pending`."""
        self.request.start(k, theta, time.monotonic())
        self.pending_future = None
        self._check_pending()

    def _check_pending(self):
        if self.request.pending is None:
            return
        expired = self.request.expired(time.monotonic(), self.get_parameter("set_timeout_s").value)
        if self.pending_future is None:
            if not self.client.services_are_ready():
                if expired:
                    self._set_failed("filter parameter service not available")
                return
            self.pending_future = self.client.set_parameters(
                [Parameter("theta", Parameter.Type.DOUBLE, self.request.pending.theta)])
            self.pending_future.add_done_callback(self._on_set_done)
        elif expired:
            self.pending_future.cancel()
            self._set_failed("set_parameters timed out")

    def _set_failed(self, reason: str):
        self.pending_future = None
        self._finish(self._rejected(reason))
        self._process()

    def _rejected(self, reason: str) -> int:
        done = self.request.failed()
        self.health.note()
        self.last_reason = f"filter rejected theta={done.theta}: {reason}"
        self.get_logger().warn(self.last_reason + f"; retry at sample {self.request.retry_at}")
        return done.sample

    def _on_set_done(self, future):
        if self.request.pending is None or future is not self.pending_future:
            return
        self.pending_future = None
        try:
            result = future.result().results[0]
            ok, reason = result.successful, result.reason
        except Exception as exc:  # service gone, timeout: treat as a rejection
            ok, reason = False, f"{type(exc).__name__}: {exc}"
        self._finish(self.request.accepted().sample if ok else self._rejected(reason))
        self._process()

    def _finish(self, k: int):
        self.done_sample = k
        st = self.core.status()
        values = {"sample": k, "phase": st["phase"], "j": st["j"], "theta": st["theta_requested"],
                  "theta_star": st["theta_star"], "J_plus": st["J_plus"], "J_minus": st["J_minus"],
                  "J_star": st["J_star"], "J_monitor": st["J_monitor"],
                  "S_star": st["S_star"], "S_monitor": st["S_monitor"],
                  "windows": st["counts"]["windows"], "alarms": st["counts"]["alarms"],
                  "iterations": st["counts"]["iterations"], "theta_rejections": self.request.rejections,
                  "counts": json.dumps(st["counts"])}
        self.publish_status(status_msg.to_msg(self.get_fully_qualified_name(), DiagnosticStatus.OK,
                                                  f"sample {k}: {st['phase']}", values))

    def _diagnostics(self):
        st = self.core.status()
        level = self.health.level(error=self.persistence_errors > 0)
        values = {"sample": self.done_sample, "persistence_errors": self.persistence_errors,
                  "measurement_age_s": diagnostics.age_s(self.last_measurement_time), "phase": st["phase"], "theta": st["theta_requested"],
                  "J_star": st["J_star"], "J_monitor": st["J_monitor"], "S_monitor": st["S_monitor"],
                  "rejected_signals": st["counts"]["rejected_signal"],
                  "theta_rejections": self.request.rejections, "rejected_inputs": self.bad_measurements,
                  "last_event": self.last_reason, "foreign_publishers": self.foreign.describe(),
                  "rejected_unauthenticated": sum(s.unauthenticated for s in self.subs),
                  "auth": self.auth.describe,
                  "unattributed_costs": self.sequencer.counts["unattributed"], **st["counts"]}
        self.pub_diag.publish(diagnostics.build(
            f"{self.get_name()}: margin adaptor", level, st["phase"], self.get_fully_qualified_name(),
            values, self.diag_stamp()))


def main(args=None) -> int:
    return spin_node(MarginAdaptorNode, args)


if __name__ == "__main__":
    sys.exit(main())
