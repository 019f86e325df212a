"""The supervisor's rclpy node (`glyco-guard run`): scenario ticks and events, and the run record.

It signs its ticks and takes measurements and statuses only if they authenticate under the run's
key (glyco_ros/message_auth.py; `auth` None: the settings from the environment)."""
from __future__ import annotations

import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rcl_interfaces.srv import SetParameters
from sensor_msgs.msg import JointState

from glyco_guard.proc.graph_names import NAMESPACE, SUPERVISOR
from glyco_guard.run.record import RunRecord, error
from glyco_guard.params.scenario_events import Event, due_events
from glyco_ros import diagnostics, qos
from glyco_ros import tick_msg
from glyco_ros.measurement_msg import MeasurementError, from_joint_state
from glyco_ros.node_auth import NodeAuth
from glyco_ros.pinned_input import PinnedSubscription
from glyco_ros.take_executor import TakeExecutor
from glyco_ros.status_msg import AdaptorStatus, FilterStatus, StatusError, values_of


def _set_parameters(client, parameters: list[Parameter]):
    """A SetParameters call (future of its Response), as AsyncParameterClient.set_parameters."""
    return client.call_async(SetParameters.Request(parameters=[p.to_parameter_msg() for p in parameters]))


class Supervisor(Node):
    """Ticks the lockstep loop on the adaptor's status, fires the scenario's events before the sample
    they are due at, and records what every node reports (`RunRecord`)."""

    def __init__(self, ctx, events: list[Event], adaptor: bool, record: RunRecord, auth=None):
        # no parameter services: nobody sets the supervisor's parameters, and every entity of this
        # node is walked at each of the executor's wake-ups on the lockstep tick path
        super().__init__(SUPERVISOR, namespace=NAMESPACE, context=ctx,
                         start_parameter_services=False)
        self.events, self.adaptor, self.record = events, adaptor, record
        # set_parameters only: an AsyncParameterClient makes six service clients, and each is one
        # more entity walked at every wake-up of the executor
        self.plant_params = self.create_client(SetParameters, "perfusion_sim/set_parameters")
        self.filter_params = self.create_client(SetParameters, "safety_filter/set_parameters")
        self.auth = NodeAuth(self, auth)
        self.pub_tick = self.create_publisher(JointState, "scenario/tick", qos.writer("scenario/tick"))
        self.publish_tick = self.auth.signer(self.pub_tick)
        plant, filter_node = f"{NAMESPACE}/perfusion_sim", f"{NAMESPACE}/safety_filter"
        adaptor_node = f"{NAMESPACE}/margin_adaptor"
        self.subs = [
            PinnedSubscription(self, JointState, "measurement", qos.monitor("measurement"), self._on_measurement,
                               on_foreign=self._on_foreign, allowed_node=plant,
                               authenticate=self.auth.verifier("measurement", plant)),
            PinnedSubscription(self, DiagnosticStatus, "safety_filter/status", qos.monitor("safety_filter/status"),
                               self._on_filter, on_foreign=self._on_foreign, allowed_node=filter_node,
                               authenticate=self.auth.verifier("safety_filter/status", filter_node)),
            PinnedSubscription(self, DiagnosticStatus, "margin_adaptor/status", qos.monitor("margin_adaptor/status"),
                               self._on_adaptor, on_foreign=self._on_foreign, allowed_node=adaptor_node,
                               authenticate=self.auth.verifier("margin_adaptor/status", adaptor_node))]
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, qos.reader("/diagnostics"))
        self.pending = {}          # sample -> adaptor status values (or measurement) to tick
        self.measured_at = {}      # sample -> steady time its measurement arrived (untick'd)
        self.next_tick = 0
        self.busy = False
        self.halted = False        # the run is stopping: no more ticks, the plant stays where it is
        self.stop_at = None        # the measurement of this sample halts the ticks (the run's end)

    def _on_foreign(self, msg, info, node_name):
        self.record.foreign[info.publisher_gid.hex()] = node_name
        self.record.unauthenticated = sum(s.unauthenticated for s in self.subs)

    def _on_measurement(self, msg, info=None):
        try:
            m = from_joint_state(msg)
        except MeasurementError as exc:
            self.record.reject(f"measurement: {exc}")
            return
        k = m["sample"]
        if not self.record.add_measurement(m):
            return               # latched repeat, or an index the plant cannot have reached
        if self.stop_at is not None and k >= self.stop_at:
            self.halt()          # the run is complete: the plant must not step past its samples
        if k > self.next_tick and not self.busy:
            # the plant stepped without some ticks (its deadline): the tick that counts is k's
            self.next_tick = k
            for j in [j for j in self.pending if j < k]:
                del self.pending[j]
        if not self.adaptor:
            self.pending[k] = AdaptorStatus(k)
        elif k >= self.next_tick:
            self.measured_at[k] = time.monotonic()
        self._advance()

    def _decoded(self, msg, codec):
        """The typed status record, or None (an unusable one is recorded as rejected)."""
        try:
            return codec.from_msg(msg)
        except StatusError as exc:
            self.record.reject(f"{exc}: {values_of(msg)}")
            return None

    def _on_filter(self, msg, info=None):
        if (st := self._decoded(msg, FilterStatus)) is None:
            return
        if not {"u_applied", "u_d"} <= st.values.keys():     # the trajectory needs both
            self.record.reject(f"filter status without u_applied/u_d: {st.values}")
            return
        self.record.add_filter(st, time.monotonic())

    def _on_adaptor(self, msg, info=None):
        if (st := self._decoded(msg, AdaptorStatus)) is None:
            return
        self.record.add_adaptor(st)
        if st.sample >= self.next_tick:
            self.pending[st.sample] = st
        self._advance()

    def tick_overdue(self, timeout_s: float):
        """Lockstep: the adaptor's status for the next sample did not come (adaptor dead or
        restarting): tick anyway after `timeout_s`, with the last known window count."""
        since = self.measured_at.get(self.next_tick)
        if since is not None and not self.busy and self.next_tick not in self.pending and \
                time.monotonic() - since > timeout_s:
            last = self.record.last_adaptor
            self.pending[self.next_tick] = AdaptorStatus(self.next_tick,
                                                         windows=last.windows if last else 0)
            self.record.ticks_without_adaptor += 1
            self._advance()

    def _on_diag(self, msg):
        for st in msg.status:
            self.record.diagnostics[st.name] = {
                "level": diagnostics.level_name(st.level), "message": st.message,
                **values_of(st)}
            self.record.diagnostics_at[st.name.split(":")[0]] = time.monotonic()

    def _advance(self):
        """Apply due events for the next sample, then tick it (in order, one at a time)."""
        while not self.busy and self.next_tick in self.pending:
            k = self.next_tick
            v = self.pending.pop(k)
            self.measured_at.pop(k, None)
            windows = v.windows
            due = due_events(self.events, k, windows)
            if due:
                self.busy = True
                fut = _set_parameters(self.plant_params,
                                      [Parameter(ev.parameter, Parameter.Type.DOUBLE, ev.value) for ev in due])
                fut.add_done_callback(lambda f, k=k: self._after_event(f, k))
                return
            self._tick(k)

    def _after_event(self, future, k):
        try:
            res = future.result()
            ok = all(r.successful for r in res.results)
            why = [r.reason for r in res.results]
        except Exception as exc:  # noqa: BLE001 - the plant's service went away
            ok, why = False, str(exc)
        if not ok:
            self.record.errors.append(error("perfusion_sim", k, f"scenario event rejected: {why}"))
        self.record.events.append({"sample": k})
        self.busy = False
        self._tick(k)
        self._advance()

    def controller_respawned(self, restarts: int) -> None:
        """The controller child died and is being restarted: the filter releases its u_desired pin
        at once (the new process has a new GID; under trust on first use it would be foreign)."""
        def done(future):
            try:
                ok = all(r.successful for r in future.result().results)
                why = [r.reason for r in future.result().results]
            except Exception as exc:  # noqa: BLE001 - the filter's service went away
                ok, why = False, str(exc)
            if not ok:
                self.record.errors.append(error("safety_filter", None,
                                                f"controller_restarts not accepted: {why}"))
        _set_parameters(self.filter_params, [Parameter("controller_restarts", Parameter.Type.INTEGER,
                                                       restarts)]).add_done_callback(done)

    def halt(self) -> None:
        """Stop ticking (SIGTERM, a dead node, the end): the supervisor still spins to collect the
        nodes' last diagnostics and the bag's drain, and must not step the plant meanwhile."""
        self.halted = True

    def _tick(self, k):
        if self.halted:
            return
        self.publish_tick(tick_msg.to_joint_state(k))
        self.record.ticks += 1
        self.next_tick = k + 1
        for stale in (self.pending, self.measured_at):   # what a skipped tick left behind, too
            for j in [j for j in stale if j <= k]:
                del stale[j]


def start_supervisor(domain: int, events, adaptor: bool, record: RunRecord, auth, samples: int):
    """The supervisor's own rclpy context on `domain`, its executor and its node (rclpy's signal
    handlers off: the run handles SIGINT/SIGTERM itself, to write the summary)."""
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    ctx = Context()
    rclpy.init(args=["glyco-guard"], context=ctx, domain_id=domain,
               signal_handler_options=SignalHandlerOptions.NO)   # our argv is not ROS args
    executor = TakeExecutor(context=ctx)     # off rclpy's per-callback path, as every node
    node = Supervisor(ctx, events, adaptor, record, auth=auth)
    node.stop_at = samples     # no tick past the last sample, however many callbacks a wake serves
    executor.add_node(node)
    return ctx, executor, node


def stop_supervisor(ctx, executor, node) -> None:
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def trigger_type():
    """std_srvs/Trigger: the plant's ~/start, the nodes' ~/ready, the recorder's ~/flush."""
    from std_srvs.srv import Trigger
    return Trigger
