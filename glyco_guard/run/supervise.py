"""`glyco-guard run`, step 3: the graph supervised, from its domain to its last diagnostics.

The supervisor's own node is the scenario executor (events such as "after monitor window 10,
disturbance_scale = 0.7" are applied through the plant's parameter service, then `scenario/tick` k is
published; in lockstep the plant waits for it) and the progress display. At the end, or on
Ctrl-C/SIGTERM, it stops its own children only: SIGINT, wait, SIGTERM, wait, SIGKILL. What happened
is handed on as an Outcome; summary.json is written by finish.py, also after a stop or a failure.
"""
from __future__ import annotations

import math
import signal
import sys
import time
from dataclasses import dataclass, field

from glyco_guard.live import view as live_view
from glyco_guard.proc.graph_names import NAMESPACE
from glyco_guard.proc.supervision import ros_env, stop_all
from glyco_guard.run.loop_cpu import LoopCpu
from glyco_guard.run import counter_node, multihost, output as run_output
from glyco_guard.run.children import Children
from glyco_guard.run.plan import RunPlan, u_desired_type
from glyco_guard.run.ready import wait_ready
from glyco_guard.run.record import error
from glyco_guard.run.type_conflicts import TypeConflictWatch
from glyco_ros.exit_codes import EXIT_FAILED, exit_for_signal
from glyco_ros.status_msg import AdaptorStatus

VIEW_MATCH_SETTLE_S = 2.0  # an every-message live view: this long for the writers to match its readers


class StopRequested(Exception):
    """SIGTERM (systemd, docker, CI time-outs) or SIGINT: stop the graph, still write the summary."""


class _StopSignal:
    """The SIGTERM/SIGINT handler. While the main loop runs it only notes the signal, and the loop
    raises StopRequested at the top of its next turn: raised from the handler itself, the exception
    can land inside rclpy's C++ -> Python conversion of a message, where pybind11 turns it into a
    TypeError that no `except StopRequested` catches (seen: 1 in ~16 SIGTERMs, no summary written).
    Before the loop (start-up waits) it raises at once, as there is no loop turn to wait for."""

    def __init__(self):
        self.name: str | None = None
        self.deferred = False

    def __call__(self, signum, _frame):
        self.name = signal.Signals(signum).name
        if not self.deferred:
            raise StopRequested(self.name)

    def check(self) -> None:
        if self.name is not None:
            raise StopRequested(self.name)


@dataclass
class Outcome:
    """What the supervised graph left for the summary."""
    domain: int
    watch: TypeConflictWatch
    wall_s: float = 0.0
    exit_code: int = 0
    failed: dict | None = None       # the run's failure (an error entry), None if it completed
    results: dict = field(default_factory=dict)   # Child.stop() of every node process
    drained: dict | None = None      # counter_node.wait_until_recorded()
    cpu: dict = field(default_factory=dict)       # loop_cpu.LoopCpu.summary(): start-up vs steady


def supervise(plan: RunPlan) -> Outcome:
    """Start the graph on its domain, run the scenario to its end (or a stop, or a failure), stop it."""
    t_wall = time.monotonic()
    stop = _StopSignal()
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    with run_output.ros_domain(plan.requested) as domain:
        print(f"glyco-guard run: ROS_DOMAIN_ID={domain} (from {plan.domain_source})", flush=True)
        graph = _Graph(plan, domain, stop, t_wall)
        try:
            graph.children.start_local()
            graph.wait_until_ready()
            graph.loop()
        except StopRequested as exc:
            graph.outcome.failed = error("glyco_guard", plan.record.latest_sample,
                                         f"stopped by {exc} before the run completed")
            print(f"glyco-guard run: {exc}: stopping the graph", file=sys.stderr, flush=True)
            graph.outcome.exit_code = exit_for_signal(str(exc))
        except RuntimeError as exc:
            graph.outcome.failed = error("glyco_guard", plan.record.latest_sample, str(exc))
            print(f"glyco-guard run: {exc}", file=sys.stderr, flush=True)
            graph.outcome.exit_code = EXIT_FAILED
        finally:
            # a second SIGTERM/SIGINT while stopping must not cut the summary short
            for sig in previous:
                signal.signal(sig, signal.SIG_IGN)
            graph.stop()
    for sig, handler in previous.items():
        signal.signal(sig, handler)
    graph.outcome.wall_s = time.monotonic() - t_wall
    return graph.outcome


class _Graph:
    """The supervisor's side of one run: its rclpy context and node, the children, the live view."""

    def __init__(self, plan: RunPlan, domain: int, stop: _StopSignal, t_wall: float):
        from glyco_guard.run.supervisor_node import start_supervisor

        self.plan, self.stop_signal, self.t_wall = plan, stop, t_wall
        args = plan.args
        env = multihost.discovery_env(ros_env(domain, log_dir=plan.out / "logs" / "ros"), plan.disc)
        multihost.apply_to_process(plan.disc)
        env["RMW_IMPLEMENTATION"] = env.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        self.ctx, self.executor, self.node = start_supervisor(domain, plan.events, plan.adaptor, plan.record,
                                                              plan.run_key.settings, plan.samples)
        watch = TypeConflictWatch(self.node, NAMESPACE, plan.record.type_conflicts, period_s=5.0,
                                  u_desired_type=u_desired_type(plan.gen))
        self.outcome = Outcome(domain=domain, watch=watch)
        self.live = live_view.start_for_run(   # --live: Foxglove
            args, domain, NAMESPACE, plan.cfg, plan.out, env, records_here=plan.records_here)
        self.children = Children(plan, env)
        self.cpu = LoopCpu(plan.samples, lambda: {n: c.pid for n, c in self.children.running.items()},
                           first_sample=getattr(args, "first_sample", 0))
        self.outcome.results = self.children.results
        self.counter = None

    def wait_until_ready(self) -> None:
        """Every node matched and ready (ready.py), then the plant is started."""
        plan, args, node = self.plan, self.plan.args, self.node
        trusted, names, remote = plan.trusted, plan.names, plan.remote
        # a user's controller (--controller-cmd, or started elsewhere) owes the graph only its
        # u_desired writer matched by the filter's reader: not /clock (sim time), not p_g0
        users = bool(args.controller_cmd) or "controller" in remote
        multihost.wait_for_remote(node, self.executor, self.children.running, remote, NAMESPACE,
                                  args.wait_remote, plan.disc, self.outcome.domain, fqns={"controller": trusted})
        expect = _expected_subscribers(plan, users)
        start_client = wait_ready(node, self.executor, self.children.running, expect,
                                  timeout=max(90.0, args.wait_remote) if remote else 90.0,
                                  expect_publishers={f"{NAMESPACE}/u_desired": 1},
                                  # a replacement controller (here or on another host)
                                  # need not offer ~/ready: then only the filter's side of
                                  # its hop is known (docs/ros_graph.md)
                                  ready_services=["safety_filter"] + (
                                      [] if args.controller_cmd or "controller" in remote
                                      else ["controller"]),
                                  view_topics=[t for t in (self.live.topics if self.live else [])
                                               if t in expect and not args.live_rate],
                                  trusted={f"{NAMESPACE}/{n}" for n in names
                                           if n != "controller"} | {node.get_fully_qualified_name()}
                                  | ({trusted} if trusted else set()),
                                  on_duplicate=lambda name, n: _duplicate_error(
                                      plan.record, name, n, plan.run_key.settings.enabled),
                                  watch=self.outcome.watch, u_type=u_desired_type(plan.gen), controller=trusted,
                                  user_controller=users)
        if self.live is not None and not args.live_rate:
            # every message from the first: the supervisor sees the view's readers before the
            # plant's writers have matched them (discovery is per participant; CI: the view
            # missed the first 17 q_glc once), so let the writers' side catch up first
            settle_until = time.monotonic() + VIEW_MATCH_SETTLE_S
            while time.monotonic() < settle_until:
                self.executor.spin_once(timeout_sec=0.05)
        if "audit_recorder" in names:  # count what the graph publishes, so the end waits for exactly that in the bag
            self.counter = counter_node.PublishedCounter(
                self.ctx, NAMESPACE, counter_node.per_sample_topics(plan.adaptor),
                u_desired_type=u_desired_type(plan.gen))
            self.counter.wait_subscribed(self.executor)
        from glyco_guard.run.supervisor_node import trigger_type
        start_client.call_async(trigger_type().Request())

    def loop(self) -> None:
        """Spin until the last sample (or the scenario's last window): restarts, progress, stalls."""
        plan, args, record = self.plan, self.plan.args, self.plan.record
        samples, stop_windows = plan.samples, plan.cfg["scenario"].get("stop_after_windows")
        last_print, stalled_since, last_k = 0, time.monotonic(), -1
        self.stop_signal.deferred = True
        while True:
            self.stop_signal.check()
            self.executor.spin_once(timeout_sec=0.05)
            if self.counter is not None:
                self.counter.drain_if_due()
            if args.mode == "lockstep" and plan.adaptor:
                self.node.tick_overdue(args.tick_timeout)
            self.outcome.watch.poll()
            self.children.restart_the_dead(self.node)
            k = record.latest_sample      # at every wake-up: a max over all samples was O(n)
            if k != last_k:
                last_k, stalled_since = k, time.monotonic()
            elif time.monotonic() - stalled_since > 120:
                raise RuntimeError(f"no progress for 120 s at sample {k}")
            if not args.quiet and (k >= last_print + args.progress_every or k >= samples):
                last_print = k if k < samples else math.inf
                _print_progress(min(k, samples), samples, record, time.monotonic() - self.t_wall)
            done_windows = stop_windows is not None and record.max_windows >= stop_windows
            self.cpu.at_sample(k, end=k >= samples or done_windows)
            if k >= samples or done_windows:
                _settle(self.executor, record, k, samples)
                break

    def stop(self) -> None:
        """The nodes stopped (the recorder last, once it holds what was published), rclpy shut down."""
        from glyco_guard.run.supervisor_node import stop_supervisor

        plan, record, children = self.plan, self.plan.record, self.children.running
        self.cpu.at_sample(record.latest_sample, end=True)       # a run cut short: the window so far
        self.node.halt()      # the spins below collect diagnostics; they must not step the plant
        self.outcome.watch.poll(force=True)     # a last look: an intruder seen late is still named
        _last_diagnostics(self.executor, record, [n for n in children if n != "audit_recorder"
                                                  and children[n].poll() is None])
        self.outcome.results.update(stop_all({n: c for n, c in children.items() if n != "audit_recorder"},
                                             timeout=10.0))
        if "audit_recorder" in children:      # the publishers are gone: let it drain, then stop
            if self.counter is not None:
                self.outcome.drained = counter_node.wait_until_recorded(
                    self.executor, self.counter, alive=lambda: children["audit_recorder"].poll() is None)
            self.outcome.results["audit_recorder"] = children["audit_recorder"].stop(timeout=10.0)
        if self.live is not None:          # the viewers are told the run ended, and why
            failed = self.outcome.failed
            record.live_view = self.live.close(
                f"glyco-guard run: the run ended at sample {record.latest_sample} of {plan.samples}"
                + ("" if failed is None else f": {failed['reason']}")
                + "; the live view is closing (the audit bag is the complete record)")
        stop_supervisor(self.ctx, self.executor, self.node)
        self.outcome.cpu = self.cpu.summary()
        plan.run_key.close()


def _expected_subscribers(plan: RunPlan, users: bool) -> dict:
    """topic -> the graph's subscribers it must have before the plant starts."""
    names, adaptor = plan.names, plan.adaptor
    rec = int("audit_recorder" in names)
    expect = {f"{NAMESPACE}/measurement": 2 + int(adaptor) + rec,
              f"{NAMESPACE}/u_desired": 1 + rec, f"{NAMESPACE}/u_applied": 1 + rec,
              f"{NAMESPACE}/p_g0": rec + int(not users), f"{NAMESPACE}/q_glc": rec,
              f"{NAMESPACE}/scenario/tick": 1 + rec, "/parameter_events": rec,
              "/diagnostics": 1 + rec}
    if plan.gen["file"]["/**/perfusion_sim"]["ros__parameters"]["publish_clock"]:
        expect["/clock"] = rec        # no node of the run is on sim time
    if adaptor:
        expect[f"{NAMESPACE}/safety_filter/status"] = 2 + rec
        expect[f"{NAMESPACE}/margin_adaptor/status"] = 2 + rec
    return expect


def _duplicate_error(record, name: str, n: int, authenticated: bool = True) -> None:
    """A second node under a trusted name at start: an error of the run (status degraded, exit 1;
    docs/security.md), not a failure: its messages fail authentication and are rejected."""
    why = "its messages do not authenticate and are rejected" if authenticated else \
        "message authentication is OFF: its messages may be taken as the real node's"
    reason = f"{n} nodes named {name} in the graph at start: one is not this run's ({why}); " \
        "find and stop it"
    record.errors.append(error("glyco_guard", None, reason))
    print(f"glyco-guard run: ERROR: {reason}", file=sys.stderr, flush=True)


def _last_diagnostics(executor, record, nodes, timeout_s: float = 1.2) -> None:
    """Before stopping the nodes: one more 1 Hz diagnostics round from each, so the summary holds
    what happened in the run's last second too (a refusal, a rejection)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s and \
            any(record.diagnostics_at.get(n, 0.0) < t0 for n in nodes if n != "controller"):
        executor.spin_once(timeout_sec=0.02)


def _settle(executor, record, k, samples, timeout_s: float = 2.0):
    """The plant has stepped every sample: wait briefly for the last filter/adaptor statuses."""
    deadline = time.monotonic() + timeout_s
    last = min(k, samples) - 1
    while time.monotonic() < deadline and last not in record.recent_filter:
        executor.spin_once(timeout_sec=0.02)


def _print_progress(k, samples, record, elapsed):
    """One line: sample k of K, adaptor phase, θ in force, the monitored cost, the sample's cost."""
    a = record.recent_adaptor.get(max((j for j in record.recent_adaptor if j <= k), default=-1)) \
        or AdaptorStatus(k)
    f = record.recent_filter.get(k) or record.recent_filter.get(k - 1)

    def num(value, fmt="{:.4f}"):
        return "-" if value is None or not math.isfinite(value) else fmt.format(value)
    print(f"[run] sample {k}/{samples}  phase={a.phase or '-'}  theta={num(f.theta if f else None)}  "
          f"J*={num(a.J_star, '{:.3f}')}  J_monitor={num(a.J_monitor, '{:.3f}')}  "
          f"windows={a.windows}  ({elapsed:.1f} s)", flush=True)


