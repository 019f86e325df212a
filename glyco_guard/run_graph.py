"""`glyco-guard run`: the scenario over ROS 2, every node its own OS process (no ros2 launch needed).

The supervisor checks --out (run_output.py), gives the run its ROS_DOMAIN_ID (--domain, else
$ROS_DOMAIN_ID, else a free one from domain_coordinator; printed and in summary.json) and localhost-only
discovery, writes the merged parameter file to DIR/params.yaml, starts perfusion_sim, controller,
safety_filter, margin_adaptor and audit_recorder with their logs in DIR/logs, waits until every
subscription is matched, then starts the plant. Its own node is the scenario executor (events such as
"after monitor window 10, disturbance_scale = 0.7" are applied through the plant's parameter service,
then `scenario/tick` k is published; in lockstep the plant waits for it) and the progress display.
At the end, or on Ctrl-C/SIGTERM, it stops its own children only: SIGINT, wait, SIGTERM, wait,
SIGKILL.

Supervision like a service manager: a node that dies is restarted (`--respawn-limit` times per
node; the adaptor resumes from its state file, the filter restarts cold, a restarted recorder writes
a new bag folder) while the plant applies its certified fallback; the plant itself is never
restarted (its death fails the run). summary.json always carries `status` (ok | degraded | failed)
and `errors` (node, sample, time, reason), also after SIGINT/SIGTERM, a node death or a stall, and
the console's last line states the outcome and the first reason.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import signal
import sys
import time
from pathlib import Path

import yaml

from glyco_guard import controller_naming, keys, live_view, loop_cpu, multihost, run_audit, run_output, \
    run_resume, run_summary, sample_log
from glyco_guard.config import ConfigFileError, load_config, scenario_file
from glyco_guard.graph_names import LIVE_VIEW_NODE, MODULES, NAMESPACE, NODES
from glyco_guard.process_supervision import Child, fatal_line, raise_if_one_exited, ros_env, stop_all
from glyco_guard.run_record import RunRecord, error
from glyco_guard.type_conflicts import TypeConflictWatch
from glyco_ros.graph_topics import U_DESIRED_TYPES, declared_type, node_of, own, u_desired_type_of
from glyco_guard.sample_log import SampleLog
from glyco_ros.exit_codes import EXIT_FAILED, EXIT_REFUSED, EXIT_USAGE, epilog, exit_for_signal, \
    exit_for_status
from glyco_ros.status_msg import AdaptorStatus


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="smoke", help="scenario file config/<name>.yaml")
    parser.add_argument("--config", action="append", default=[], help="extra parameter file(s)")
    parser.add_argument("--samples", type=int, default=None, help="override the scenario's samples")
    parser.add_argument("--seed", type=int, default=None, help="override the seed")
    parser.add_argument("--resume", default=None, metavar="DIR",
                        help="resume the stopped run in DIR: same command, the adaptor from its state, "
                             "the plant from the next sample (into DIR/resume.<n>/)")
    parser.add_argument("--out", required=False,
                        help="output folder: new or empty (a caller's run.log is allowed)")
    parser.add_argument("--force", action="store_true",
                        help="use a non-empty --out: a previous run's artefacts there are removed, "
                             "other files are left alone")
    parser.add_argument("--domain", type=int, default=None, metavar="D",
                        help="ROS_DOMAIN_ID of the run (default: $ROS_DOMAIN_ID, else a free one)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--time-scale", type=float, default=1.0,
                        help="realtime: wall seconds per plant second (e.g. 0.001)")
    parser.add_argument("--no-record", action="store_true", help="do not start the audit recorder")
    parser.add_argument("--controller-cmd", default=None,
                        help="replace our controller: a command line started instead (it gets the same "
                             "--ros-args: params file, and -r __node:= -r __ns:= making it the "
                             "--controller-node)")
    parser.add_argument("--controller-remap", action="append", default=[],
                        help="topic remap for the replacement controller, e.g. my_command:=u_desired")
    parser.add_argument("--controller-type", choices=tuple(t.rsplit("/", 1)[-1] for t in U_DESIRED_TYPES),
                        default=None,
                        help="the type of the controller's u_desired: Float64 (data; the default) or "
                             "Float64MultiArray (data[0]), unstamped, paired by arrival; JointState, "
                             "stamped (the measurement's header.stamp, or a 'sample' entry; u_desired "
                             "by name), paired exactly (the filter's u_desired_type; the recorder and "
                             "readiness use it)")
    parser.add_argument("--answer-settle", type=float, default=None, metavar="S",
                        help="unstamped answers: after each measurement wait S seconds and use the "
                             "newest answer (a controller on a timer: >= 2 of its periods; the "
                             "filter's answer_settle_s)")
    controller_naming.add_argument(parser)
    parser.add_argument("--compare-inprocess", action="store_true",
                        help="also run the in-process loop and report equivalence_max_abs_diff")
    parser.add_argument("--respawn-limit", type=int, default=3,
                        help="restarts allowed per node (not the plant) before the run fails; 0 = none")
    parser.add_argument("--tick-timeout", type=float, default=1.0,
                        help="lockstep: seconds to wait for the adaptor's status before ticking anyway")
    parser.add_argument("--progress-every", type=int, default=100, metavar="N",
                        help="print a progress line every N samples (and at the end)")
    parser.add_argument("--quiet", action="store_true")
    multihost.add_arguments(parser)
    live_view.add_arguments(parser)
    parser.epilog = epilog()
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.error = lambda message: parser.exit(   # bad usage: EX_USAGE, as the epilog says
        EXIT_USAGE, f"{parser.format_usage()}{parser.prog}: error: {message}\n")


# ---------------------------------------------------------------------------------------- params
def user_controller(args) -> bool:
    """A user's controller drives this run (--controller-cmd, or one started elsewhere): it may be
    on sim time, so in lockstep the plant publishes /clock for it (docs/ros_graph.md, Time)."""
    return bool(getattr(args, "controller_cmd", None)) or \
        "controller" not in multihost.parse_nodes(getattr(args, "nodes", None))


def node_params(cfg: dict, args, out: Path) -> dict:
    """The params-file content for every node of this run (ROS 2 format)."""
    sc = cfg["scenario"]
    seed = args.seed if args.seed is not None else int(cfg.get("**", {}).get("seed", sc.get("seed", 0)))
    samples = args.samples if args.samples is not None else int(sc.get("samples", 300))
    adaptor = bool(sc.get("adaptor", True))
    lock = args.mode == "lockstep"
    p = {name: dict(cfg[name]) for name in NODES}
    for name in NODES:
        p[name].pop("seed", None)
        # no node of the run needs sim time: measurements carry t_k, watchdogs are steady and
        # diagnostics are stamped with the sample's plant time (glyco_ros.diagnostics.SampleStamp)
        p[name]["use_sim_time"] = False
    p["perfusion_sim"].update(seed=seed, mode=args.mode, samples=samples, time_scale=args.time_scale,
                              wait_for_tick=lock, publish_clock=lock and user_controller(args))
    p["margin_adaptor"].update(mode=args.mode)
    p["controller"].update(seed=seed)
    if getattr(args, "controller_cmd", None):    # a user's controller: sim time only if it asks
        p["controller"].pop("use_sim_time")
    p["safety_filter"]["controller_node"] = getattr(args, "controller_node", controller_naming.DEFAULT)
    p["safety_filter"].update(mode=args.mode, wait_for_adaptor=lock and adaptor,
                              reactor=cfg["perfusion_sim"].get("reactor", {}))
    _controller_params(p, cfg, args)
    if "theta" in sc:
        p["safety_filter"]["theta"] = float(sc["theta"])
    p["margin_adaptor"].update(state_path=str(Path(getattr(args, "state_dir", None) or out)
                                              / "margin_adaptor_state.json"))
    if getattr(args, "first_sample", 0):
        p["perfusion_sim"]["first_sample"] = args.first_sample
        p["controller"]["first_sample"] = args.first_sample
    plan = getattr(args, "resume_plan", None)
    if plan is not None and plan.point is not None:     # the plant from its recorded state
        p["perfusion_sim"]["resume_file"] = str(out / run_resume.PLANT_RESUME_FILE)
    if plan is not None and plan.theta is not None:     # the θ the adaptor has in force
        p["safety_filter"]["theta"] = plan.theta
    p["audit_recorder"].update(output_dir=str(out / "bag"))
    return {"seed": seed, "samples": samples, "adaptor": adaptor,
            # '/**/name': matches the node in any namespace (plain 'name' would not match /perfusion/name)
            "file": {f"/**/{name}": {"ros__parameters": params} for name, params in p.items()}}


def _controller_params(p: dict, cfg: dict, args) -> None:
    """How the filter takes the controller's answer (--controller-type, --answer-settle, or the
    config's safety_filter block); the recorder reads u_desired as the same type. In real time the
    filter waits for the answer to k at most a quarter of the plant's period (it steps then)."""
    from perfusion_sim.resume_point import SAMPLE_MINUTES
    from safety_filter_node.input_pairing import PairingConfig
    sf = p["safety_filter"]
    if getattr(args, "controller_type", None):
        sf["u_desired_type"] = u_desired_type_of(args.controller_type)
    if getattr(args, "answer_settle", None) is not None:
        sf["answer_settle_s"] = float(args.answer_settle)
    p["audit_recorder"]["u_desired_type"] = u_desired_type_of(sf.get("u_desired_type"))
    if args.mode == "realtime" and "answer_deadline_s" not in cfg["safety_filter"]:
        period_s = SAMPLE_MINUTES * 60.0 * args.time_scale
        sf["answer_deadline_s"] = round(min(PairingConfig().answer_deadline_s, 0.25 * period_s), 6)


class ControllerTypeError(ValueError):
    """--controller-type that the run's own controller cannot speak."""


def _check_controller_type(args, cfg: dict, local_nodes) -> None:
    """Our own controller publishes Float64: another type needs the user's controller."""
    wanted = u_desired_type_of(getattr(args, "controller_type", None)
                               or cfg["safety_filter"].get("u_desired_type"))
    if wanted != U_DESIRED_TYPES[0] and not args.controller_cmd and "controller" in local_nodes:
        raise ControllerTypeError(
            f"u_desired is {wanted}, but our controller publishes {U_DESIRED_TYPES[0]}: give "
            "your controller (--controller-cmd), or start it yourself (--nodes without controller)")


def u_desired_type(gen: dict) -> str:
    """The run's u_desired type (full name), from its params file."""
    return gen["file"]["/**/audit_recorder"]["ros__parameters"]["u_desired_type"]


# ---------------------------------------------------------------------------------------- ROS side
def _wait_ready(node, executor, children, expect, timeout=90.0, expect_publishers=None,
                ready_services=(), view_topics=(), trusted=(), on_duplicate=None, watch=None,
                u_type=None, controller=None, user_controller=False):
    """Block until the plant's start service, every subscription in `expect`, every publisher in
    `expect_publishers` exist and each node in `ready_services` answers its `~/ready` with success
    (its volatile writers and readers matched by its own participant: glyco_ros.readiness).
    Only endpoints of the graph's declared type count (u_desired: `u_type`, the configured one);
    `watch` names the others as it goes.
    Meanwhile `on_duplicate(name, n)` is called once per name of `trusted` (fully qualified node
    names) that the graph lists more than once.
    `controller` (the trusted fqn, None: trust on first use): its u_desired writer is looked for
    by name, and a cause already known (it publishes u_desired as another type) fails at once."""
    duplicates: set = set()
    start_client = node.create_client(_trigger_type(), "perfusion_sim/start")
    ready = {name: node.create_client(_trigger_type(), f"{name}/ready") for name in ready_services}
    pending: dict = {}
    answers = {name: "no ~/ready service yet" for name in ready_services}
    deadline = time.monotonic() + timeout
    short, missing, no_writer_since, writer_since = [], [], None, None
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
        raise_if_one_exited(children)
        if on_duplicate is not None:
            for name, n in _duplicate_nodes(node, trusted).items():
                if name not in duplicates:
                    duplicates.add(name)
                    on_duplicate(name, n)
        if watch is not None:
            watch.poll()
        short = [(topic, n) for topic, n in expect.items() if _graph_subscribers(node, topic, u_type) < n]
        missing = [f"{topic} ({n} subscriber(s) wanted)" for topic, n in short] + \
            [f"{topic} ({n} publisher(s) wanted)" for topic, n in (expect_publishers or {}).items()
             if len(own(node.get_publishers_info_by_topic(topic), declared_type(topic, NAMESPACE, u_type))) < n]
        why, kind = controller_writer(node, controller, u_type)
        no_writer_since = (no_writer_since or time.monotonic()) if kind == "no_writer" else None
        if kind == "type" or (no_writer_since is not None
                              and time.monotonic() - no_writer_since > NO_WRITER_GRACE_S):
            raise RuntimeError(f"graph not ready: {why}" + (
                "" if kind == "type" else f" ({NO_WRITER_GRACE_S:g} s after it joined the graph)"))
        missing += [why] if why else []
        writer_since = None if kind else (writer_since or time.monotonic())
        if user_controller and controller and writer_since is not None and \
                time.monotonic() - writer_since < INPUT_GRACE_S and not _reads_the_plant(node, controller):
            # its input not matched yet: the plant's sample 0 would go unanswered (a fallback)
            missing.append(f"{controller}: no reader of {', '.join(PLANT_OUTPUTS)} yet")
        for name, client in ready.items():
            future, asked = pending.get(name, (None, 0.0))
            if future is not None and future.done():
                del pending[name]
                answer = future.result()
                answers[name] = "connected" if answer.success else answer.message
            elif future is not None and time.monotonic() - asked > READY_RETRY_S:
                # the service may answer before its reply reaches a reader discovery has not
                # matched yet (Fast DDS: "failed to send response (timeout)"): ask again
                client.remove_pending_request(future)
                del pending[name]
            elif future is None and answers[name] != "connected" and client.service_is_ready():
                pending[name] = (client.call_async(_trigger_type().Request()), time.monotonic())
        missing += [f"{name}: {answers[name]}" for name in ready_services if answers[name] != "connected"]
        # an every-message live view promises every message from the first: its readers first
        missing += [f"{topic} (the live view's reader)" for topic in view_topics
                    if _graph_subscribers(node, topic, u_type) == len(own(
                        node.get_subscriptions_info_by_topic(topic), declared_type(topic, NAMESPACE, u_type)))]
        if not missing and start_client.service_is_ready():
            for client in ready.values():
                node.destroy_client(client)
            return start_client
    # who the supervisor's graph does show on each short topic: a failure that explains itself;
    # the controller's own reason first (the most common start-up problem of a new controller)
    missing = [f"{topic} ({n} subscriber(s) wanted, seen: {_subscriber_nodes(node, topic)})"
               for topic, n in short] + missing[len(short):]
    why, _ = controller_writer(node, controller, u_type)
    if why:
        missing = [why] + [m for m in missing if m != why]
    raise RuntimeError(f"graph not ready after {timeout} s: missing {missing or ['plant start service']}")


VIEW_MATCH_SETTLE_S = 2.0  # an every-message live view: this long for the writers to match its readers
READY_RETRY_S = 3.0      # a ~/ready call unanswered this long is asked again (a lost reply)
INPUT_GRACE_S = 10.0     # a user's controller with its writer up: this long for its reader of the plant
PLANT_OUTPUTS = ("measurement", "p_g0", "q_glc")


def _reads_the_plant(node, fqn: str) -> bool:
    """Whether node `fqn` reads one of the plant's outputs (a controller that reads something else,
    e.g. a plant gateway, is waited for INPUT_GRACE_S only)."""
    return any(node_of(i) == fqn for t in PLANT_OUTPUTS
               for i in node.get_subscriptions_info_by_topic(f"{NAMESPACE}/{t}"))


NO_WRITER_GRACE_S = 10.0    # the trusted node is up, but no u_desired writer for this long: fail


def controller_writer(node, fqn: str | None, u_type: str | None = None) -> tuple[str | None, str | None]:
    """What the trusted controller `fqn` still lacks for the graph, in words (None: its u_desired
    writer is there, of the declared type), and which case: 'type' (it publishes u_desired only
    as another type: known fatal, waiting cannot help), 'no_writer' (it is in the graph without
    one: fatal after NO_WRITER_GRACE_S), 'absent' (not in the graph yet) or None."""
    topic = f"{NAMESPACE}/u_desired"
    declared = declared_type(topic, NAMESPACE, u_type)
    writers = node.get_publishers_info_by_topic(topic)
    if fqn is None:     # trust on first use: any one writer of the declared type will do
        return (None, None) if own(writers, declared) else \
            ("no writer of u_desired (trust on first use: the first sole publisher is trusted)", "absent")
    mine = [w for w in writers if node_of(w) == fqn]
    if any(w.topic_type == declared for w in mine):
        return None, None
    if mine:
        return (f"node {fqn} publishes u_desired as {mine[0].topic_type} but the filter expects "
                f"{declared} (change the controller's type, or the filter's: --controller-type)"), "type"
    ns, base = controller_naming.split(fqn)
    if (base, ns) not in set(node.get_node_names_and_namespaces()):
        seen = sorted({node_of(w) for w in writers if w.topic_type == declared})
        return (f"no writer of u_desired from {fqn}: the node is not in the graph"
                + (f" (u_desired is published by {', '.join(seen)}: name that node with "
                   "--controller-node, or start yours as it)" if seen else "")), "absent"
    try:
        its = [(t, ty) for t, ty in node.get_publisher_names_and_types_by_node(base, ns)
               if not t.startswith(("/rosout", "/parameter_events"))]
    except Exception:    # noqa: BLE001 — the node left the graph between the two looks
        its = []
    listed = "; ".join(f"{t} as {', '.join(ty)}" for t, ty in its)
    return (f"no writer of u_desired from {fqn}: the node is in the graph but does not publish "
            f"{topic}" + (f" (it publishes {listed}: remap its output, e.g. --controller-remap "
                          f"{its[0][0].rsplit('/', 1)[-1]}:=u_desired)" if its else "")), "no_writer"


def _duplicate_nodes(node, trusted) -> dict:
    """Fully-qualified names among `trusted` that more than one node in the graph holds (issue #24:
    a node up under a trusted name before the run is an error named at start, not a silent pin)."""
    seen: dict = {}
    for name, ns in node.get_node_names_and_namespaces():
        fqn = f"{ns.rstrip('/')}/{name}"
        if fqn in trusted:
            seen[fqn] = seen.get(fqn, 0) + 1
    return {fqn: n for fqn, n in seen.items() if n > 1}


def _graph_subscribers(node, topic: str, u_type: str | None = None) -> int:
    """Subscribers of `topic` that are the graph's: an operator's live view (readers made while a
    Foxglove client watches) must not stand in for a node that has not subscribed yet.
    Only readers of the graph's type count (a stray reader of another type never matches)."""
    infos = own(node.get_subscriptions_info_by_topic(topic), declared_type(topic, NAMESPACE, u_type))
    return sum(1 for i in infos if i.node_name != LIVE_VIEW_NODE)


def _subscriber_nodes(node, topic: str) -> str:
    """Who the supervisor's graph shows reading `topic` (for a not-ready message that explains itself)."""
    names = sorted(f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                   for i in node.get_subscriptions_info_by_topic(topic))
    return ", ".join(names) or "none"


def _trigger_type():
    from std_srvs.srv import Trigger
    return Trigger


# ---------------------------------------------------------------------------------------- run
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


RESPAWNABLE = ("controller", "safety_filter", "margin_adaptor", "audit_recorder")


RESUMED_ARGS = ("scenario", "config", "samples", "seed", "mode", "time_scale", "no_record",
                "controller_cmd", "controller_remap", "controller_node", "respawn_limit", "tick_timeout",
                "controller_type", "answer_settle")


def _resume_args(args) -> str | None:
    """Fill `args` from the stopped (or killed) run in args.resume (run_resume.py); returns an
    error line or None."""
    try:
        plan = run_resume.plan(args, RESUMED_ARGS, NAMESPACE)
    except run_resume.ResumeError as exc:
        return str(exc)
    for key in RESUMED_ARGS:
        setattr(args, key, plan.command[key])
    args.first_sample = plan.first_sample
    args.state_dir = str(plan.prev_dir)
    args.out = str(plan.out)
    args.resume_plan = plan
    print(plan.message, flush=True)
    return None


def run(args) -> int:
    import rclpy
    from rclpy.context import Context

    from glyco_guard.scenario_events import Event
    from glyco_guard.supervisor_node import Supervisor
    from glyco_ros.take_executor import TakeExecutor

    if args.resume:
        why = _resume_args(args)
        if why:     # the state to resume from is refused (sysexits' EX_CONFIG, as a node's refusal)
            print(f"glyco-guard run: {why}", file=sys.stderr)
            return EXIT_REFUSED
    elif not args.out:
        print("glyco-guard run: give --out DIR (or --resume DIR)", file=sys.stderr)
        return EXIT_USAGE
    try:
        cfg = load_config(scenario_file(args.scenario), *args.config)
    except ConfigFileError as exc:
        print(f"glyco-guard run: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        requested, domain_source = run_output.requested_domain(args.domain)
        local_nodes = multihost.parse_nodes(args.nodes)
        _check_controller_type(args, cfg, local_nodes)
        disc = multihost.parse_discovery(args.discovery)
        trusted = controller_naming.trusted_fqn(args.controller_node, NAMESPACE)
        if args.controller_cmd and "controller" not in local_nodes:
            raise multihost.MultiHostError("--controller-cmd starts the controller on this host: "
                                           "keep controller in --nodes (or drop --controller-cmd)")
        out = run_output.prepare_out(args.out, force=args.force)
    except (run_output.OutputDirError, run_output.DomainError, multihost.MultiHostError,
            ControllerTypeError, controller_naming.ControllerNameError) as exc:
        print(f"glyco-guard run: {exc}", file=sys.stderr)
        return EXIT_USAGE
    reserve = _reserve_space(out)
    gen = node_params(cfg, args, out)
    command = dict({k: getattr(args, k) for k in RESUMED_ARGS}, total_samples=gen["samples"])
    run_resume.write_run_file(out, command, gen["adaptor"])     # for --resume if we are killed
    plan = getattr(args, "resume_plan", None)
    if plan is not None and plan.point is not None:
        from perfusion_sim.resume_point import write_resume_point
        write_resume_point(out / run_resume.PLANT_RESUME_FILE, plan.point)
    params_path = out / "params.yaml"
    params_path.write_text(yaml.safe_dump(json.loads(json.dumps(gen["file"])), sort_keys=False))
    try:
        events = [Event.from_dict(e, f"scenario.events[{i}]")
                  for i, e in enumerate(cfg["scenario"].get("events", []) or [])]
    except ValueError as exc:
        print(f"glyco-guard run: {exc}", file=sys.stderr)
        return EXIT_USAGE
    samples, adaptor = gen["samples"], gen["adaptor"]
    stop_windows = cfg["scenario"].get("stop_after_windows")
    names = [n for n in NODES if (adaptor or n != "margin_adaptor") and
             (not args.no_record or n != "audit_recorder")]
    remote = multihost.remote_nodes(local_nodes, names)     # started by `glyco-guard serve` elsewhere
    record = RunRecord(samples=SampleLog(out / sample_log.FILE))   # per-sample data: streamed
    try:    # the key: this run's own, or the shared file the other hosts' `serve` uses
        # a controller elsewhere signs nothing the graph checks (u_desired is pinned by name): a
        # user's own controller started by hand needs no key file
        keyed = [n for n in remote if n != "controller"]
        if keyed and not keys.shared_key_file(args):
            raise keys.KeyFileError(
                f"nodes on other hosts ({', '.join(keyed)}) need the key they share with this "
                "run: --key-file PATH (the file given to `glyco-guard serve --key-file`; "
                "`glyco-guard key new PATH` makes one)")
        run_key = keys.RunKey(keys.shared_key_file(args) if keyed else args.key_file)
    except (keys.KeyFileError, OSError) as exc:
        print(f"glyco-guard run: {exc}", file=sys.stderr)
        return EXIT_USAGE
    t_wall = time.monotonic()
    exit_code, children, results, failed, counter, drained = 0, {}, {}, None, None, None
    stop = _StopSignal()
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    with run_output.ros_domain(requested) as domain:
        print(f"glyco-guard run: ROS_DOMAIN_ID={domain} (from {domain_source})", flush=True)
        env = multihost.discovery_env(ros_env(domain, log_dir=out / "logs" / "ros"), disc)
        multihost.apply_to_process(disc)
        env["RMW_IMPLEMENTATION"] = env.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        ros_args = ["--ros-args", "--params-file", str(params_path), "-r", f"__ns:={NAMESPACE}"]
        ctx = Context()
        rclpy.init(args=["glyco-guard"], context=ctx, domain_id=domain,
                   signal_handler_options=_no_rclpy_signals())   # our argv is not ROS args
        executor = TakeExecutor(context=ctx)     # off rclpy's per-callback path, as every node
        node = Supervisor(ctx, events, adaptor, record, auth=run_key.settings)
        node.stop_at = samples     # no tick past the last sample, however many callbacks a wake serves
        executor.add_node(node)
        watch = TypeConflictWatch(node, NAMESPACE, record.type_conflicts, period_s=5.0,
                                  u_desired_type=u_desired_type(gen))
        live = live_view.start_for_run(   # --live: Foxglove
            args, domain, NAMESPACE, cfg, out, env,
            records_here="audit_recorder" in names and "audit_recorder" not in remote)

        def argv_of(name: str, restart: int = 0) -> list[str]:
            if name == "controller" and args.controller_cmd:
                # the child IS the trusted node, whatever it calls itself (its own namespace too)
                return shlex.split(args.controller_cmd) + ros_args[:3] + \
                    (controller_naming.child_remaps(trusted) or ros_args[3:]) + \
                    [a for r in args.controller_remap for a in ("-r", r)]
            argv = [sys.executable, "-m", "glyco_ros.node_launcher", MODULES[name]] + ros_args
            if name == "audit_recorder":
                bag = out / ("bag" if restart == 0 else f"bag.{restart}")
                record.bags.append(str(bag))
                argv += ["-p", f"output_dir:={bag}"]
            return argv

        def start(name: str, restart: int = 0) -> None:
            argv = argv_of(name, restart)
            log = out / "logs" / (f"{name}.log" if restart == 0 else f"{name}.{restart}.log")
            children[name] = Child(argv, env=run_key.env(env, name), log_path=log,
                                   defer_sigint=argv[2:3] == ["glyco_ros.node_launcher"])
            pids[name] = children[name].pid
            (out / "pids.json").write_text(json.dumps(pids) + "\n")   # for operators and fault tests

        pids: dict[str, int] = {}
        cpu = loop_cpu.LoopCpu(samples, lambda: {n: c.pid for n, c in children.items()},
                               first_sample=getattr(args, "first_sample", 0))

        def sample_now() -> int:
            return record.latest_sample      # called at every wake-up: a max over all samples was O(n)

        try:
            for name in names:
                if name not in remote:
                    start(name)
            if args.controller_cmd:
                print(controller_naming.console_line(args.controller_cmd, trusted), flush=True)
            rec = int("audit_recorder" in names)
            # a user's controller (--controller-cmd, or started elsewhere) owes the graph only its
            # u_desired writer matched by the filter's reader: not /clock (sim time), not p_g0
            users = bool(args.controller_cmd) or "controller" in remote
            expect = {f"{NAMESPACE}/measurement": 2 + int(adaptor) + rec,
                      f"{NAMESPACE}/u_desired": 1 + rec, f"{NAMESPACE}/u_applied": 1 + rec,
                      f"{NAMESPACE}/p_g0": rec + int(not users), f"{NAMESPACE}/q_glc": rec,
                      f"{NAMESPACE}/scenario/tick": 1 + rec, "/parameter_events": rec,
                      "/diagnostics": 1 + rec}
            if gen["file"]["/**/perfusion_sim"]["ros__parameters"]["publish_clock"]:
                expect["/clock"] = rec        # no node of the run is on sim time
            if adaptor:
                expect[f"{NAMESPACE}/safety_filter/status"] = 2 + rec
                expect[f"{NAMESPACE}/margin_adaptor/status"] = 2 + rec
            multihost.wait_for_remote(node, executor, children, remote, NAMESPACE, args.wait_remote,
                                      disc, domain, fqns={"controller": trusted})
            start_client = _wait_ready(node, executor, children, expect,
                                       timeout=max(90.0, args.wait_remote) if remote else 90.0,
                                       expect_publishers={f"{NAMESPACE}/u_desired": 1},
                                       # a replacement controller (here or on another host)
                                       # need not offer ~/ready: then only the filter's side of
                                       # its hop is known (docs/ros_graph.md)
                                       ready_services=["safety_filter"] + (
                                           [] if args.controller_cmd or "controller" in remote
                                           else ["controller"]),
                                       view_topics=[t for t in (live.topics if live else [])
                                                    if t in expect and not args.live_rate],
                                       trusted={f"{NAMESPACE}/{n}" for n in names
                                                if n != "controller"} | {node.get_fully_qualified_name()}
                                       | ({trusted} if trusted else set()),
                                       on_duplicate=lambda name, n: _duplicate_error(
                                           record, name, n, run_key.settings.enabled),
                                       watch=watch, u_type=u_desired_type(gen), controller=trusted,
                                       user_controller=users)
            if live is not None and not args.live_rate:
                # every message from the first: the supervisor sees the view's readers before the
                # plant's writers have matched them (discovery is per participant; CI: the view
                # missed the first 17 q_glc once), so let the writers' side catch up first
                settle_until = time.monotonic() + VIEW_MATCH_SETTLE_S
                while time.monotonic() < settle_until:
                    executor.spin_once(timeout_sec=0.05)
            if rec:  # count what the graph publishes, so the end waits for exactly that in the bag
                counter = run_audit.PublishedCounter(ctx, NAMESPACE, run_audit.per_sample_topics(adaptor),
                                                     u_desired_type=u_desired_type(gen))
                counter.wait_subscribed(executor)
            start_client.call_async(_trigger_type().Request())
            last_print, stalled_since, last_k = 0, time.monotonic(), -1
            stop.deferred = True
            while True:
                stop.check()
                executor.spin_once(timeout_sec=0.05)
                if counter is not None:
                    counter.drain_if_due()
                if args.mode == "lockstep" and adaptor:
                    node.tick_overdue(args.tick_timeout)
                watch.poll()
                for name, child in list(children.items()):
                    code = child.poll()
                    if code is None:
                        continue
                    results.setdefault(f"{name}#{record.restarts.get(name, 0)}", child.stop())
                    n = record.restarts.get(name, 0)
                    if code == EXIT_REFUSED:     # it refused its state file: a restart reads it again
                        raise RuntimeError(f"node {name} refused to start (exit code {code}) at sample "
                                           f"{sample_now()}: {fatal_line(child.log_path)}; not "
                                           "restarted (the same file would be read again)")
                    if name not in RESPAWNABLE:
                        raise RuntimeError(f"node {name} died with exit code {code} at sample "
                                           f"{sample_now()} (log: {child.log_path}); the plant is not "
                                           "restarted")
                    if n >= args.respawn_limit:
                        raise RuntimeError(f"node {name} died with exit code {code} at sample "
                                           f"{sample_now()} after {n} restart(s) (log: {child.log_path})")
                    record.restarts[name] = n + 1
                    record.errors.append(error(name, sample_now(),
                                                   f"died with exit code {code}; restart {n + 1} of "
                                                   f"{args.respawn_limit}"))
                    print(f"glyco-guard run: node {name} died (exit code {code}) at sample "
                          f"{sample_now()}; restarting it ({n + 1}/{args.respawn_limit})",
                          file=sys.stderr, flush=True)
                    if name == "controller":     # a respawned controller is always re-pinned
                        node.controller_respawned(n + 1)
                    start(name, n + 1)
                k = sample_now()
                if k != last_k:
                    last_k, stalled_since = k, time.monotonic()
                elif time.monotonic() - stalled_since > 120:
                    raise RuntimeError(f"no progress for 120 s at sample {k}")
                if not args.quiet and (k >= last_print + args.progress_every or k >= samples):
                    last_print = k if k < samples else math.inf
                    _print_progress(min(k, samples), samples, record, time.monotonic() - t_wall)
                done_windows = stop_windows is not None and record.max_windows >= stop_windows
                cpu.at_sample(k, end=k >= samples or done_windows)
                if k >= samples or done_windows:
                    _settle(executor, record, k, samples)
                    break
        except StopRequested as exc:
            failed = error("glyco_guard", sample_now(), f"stopped by {exc} before the run completed")
            print(f"glyco-guard run: {exc}: stopping the graph", file=sys.stderr, flush=True)
            exit_code = exit_for_signal(str(exc))
        except RuntimeError as exc:
            failed = error("glyco_guard", sample_now(), str(exc))
            print(f"glyco-guard run: {exc}", file=sys.stderr, flush=True)
            exit_code = EXIT_FAILED
        finally:
            # a second SIGTERM/SIGINT while stopping must not cut the summary short
            for sig in previous:
                signal.signal(sig, signal.SIG_IGN)
            cpu.at_sample(sample_now(), end=True)       # a run cut short: the window so far
            node.halt()      # the spins below collect diagnostics; they must not step the plant
            watch.poll(force=True)     # a last look: an intruder seen late is still named
            _last_diagnostics(executor, record, [n for n in children if n != "audit_recorder"
                                                  and children[n].poll() is None])
            results.update(stop_all({n: c for n, c in children.items() if n != "audit_recorder"},
                                    timeout=10.0))
            if "audit_recorder" in children:      # the publishers are gone: let it drain, then stop
                if counter is not None:
                    drained = run_audit.wait_until_recorded(
                        executor, counter, alive=lambda: children["audit_recorder"].poll() is None)
                results["audit_recorder"] = children["audit_recorder"].stop(timeout=10.0)
            if live is not None:          # the viewers are told the run ended, and why
                record.live_view = live.close(
                    f"glyco-guard run: the run ended at sample {sample_now()} of {samples}"
                    + ("" if failed is None else f": {failed['reason']}")
                    + "; the live view is closing (the audit bag is the complete record)")
            executor.shutdown()
            node.destroy_node()
            rclpy.try_shutdown(context=ctx)
            run_key.close()
    for sig, handler in previous.items():
        signal.signal(sig, handler)
    wall_s = time.monotonic() - t_wall
    if failed is not None:
        record.errors.insert(0, failed)
    from_bag = run_summary.fill_missed_measurements(record, record.bags) \
        if "audit_recorder" in names and "audit_recorder" not in remote else []
    summary = run_summary.summarise(record, results, gen, args, wall_s, events)
    summary.update(cpu.summary())
    watch.announce(summary["type_conflicts"])     # those only the recorder saw, on the console too
    if from_bag:
        summary["measurements_from_bag"] = from_bag
    mismatch = run_summary.input_check_error(summary)
    if mismatch is not None:     # the plant's record disagrees with the filter's: the run fails
        record.errors.insert(int(failed is not None), mismatch)
        failed = failed or mismatch
    summary["command"] = command
    summary["adaptor"] = gen["adaptor"]
    summary["first_sample"] = getattr(args, "first_sample", 0)
    if args.resume:
        summary["resumed_from"] = str(args.resume)
        summary["resume_sources"] = plan.sources
    summary["ros_domain_id"] = domain
    summary["message_auth"] = run_key.describe
    summary.update(multihost.summary_part(record, names, remote, disc, out))
    if drained is not None:
        summary["recorder_drain"] = drained
        if drained["error"]:
            record.errors.append(error("audit_recorder", None, drained["error"]))
    try:
        run_summary.finish_summary(summary, record, cfg, gen, args, out, wall_s, exit_code, failed)
    except OSError as exc:      # a full disk: free the reserve, so that the results still fit
        record.errors.append(error("glyco_guard", None, f"the disk filled up: {exc}; "
                                       "results written into the space reserved at the start"))
        reserve.unlink(missing_ok=True)
        try:
            run_summary.finish_summary(summary, record, cfg, gen, args, out, wall_s, EXIT_FAILED, failed)
        except OSError as exc2:
            record.errors.append(error("glyco_guard", None, f"cannot write results: {exc2}"))
            exit_code = exit_code or EXIT_FAILED
    if not record.samples.flush_held():      # a full disk even after the reserve was freed
        record.errors.append(error("glyco_guard", None, f"{record.samples.error}: the lines from "
                                   "then on are in this summary, not in samples.jsonl"))
    record.samples.close()
    summary["errors"] = record.errors
    summary["warnings"] = run_summary.warnings(summary)
    if args.resume and plan.sources.get("killed_part"):
        summary["warnings"].append(
            f"glyco_guard: resumed at sample {plan.first_sample} a run whose supervisor was killed "
            f"(no summary.json in {plan.sources['killed_part']}): the plant restarted from its "
            "recorded state"
            + (f"; samples {plan.sources['superseded_samples']} of the killed part superseded"
               if plan.sources.get("superseded_samples") else ""))
    summary["status"] = "failed" if failed is not None or exit_code else \
        ("degraded" if record.errors or summary["warnings"] else "ok")
    text = json.dumps(summary, indent=2, default=run_summary.json_default) + "\n"
    try:
        try:
            (out / "summary.json").write_text(text)
        except OSError:
            reserve.unlink(missing_ok=True)
            (out / "summary.json").write_text(text)
        wrote = f"wrote {out}"
    except OSError as exc:
        wrote = f"could not write {out / 'summary.json'}: {exc.strerror}"
        exit_code = exit_code or EXIT_FAILED
    reserve.unlink(missing_ok=True)
    for err in record.errors:
        print(f"glyco-guard run: {err['node']} (sample {err['sample']}): {err['reason']}", file=sys.stderr)
    first = f"; first reason: {record.errors[0]['node']}: {record.errors[0]['reason']}" \
        if record.errors else ""
    print(f"glyco-guard run: {summary['status'].upper()}: {summary['samples']} samples in {wall_s:.1f} s, "
          f"{summary['missed_steps']} missed steps, {summary['fallbacks']} fallbacks; {wrote}{first}",
          flush=True)
    # glyco_ros/exit_codes.py: 0 ok, 1 degraded (completed with warnings or named errors), 2 failed
    return exit_code or exit_for_status(summary["status"])


def _duplicate_error(record, name: str, n: int, authenticated: bool = True) -> None:
    """A second node under a trusted name at start: an error of the run (status degraded, exit 1;
    docs/security.md), not a failure: its messages fail authentication and are rejected."""
    why = "its messages do not authenticate and are rejected" if authenticated else \
        "message authentication is OFF: its messages may be taken as the real node's"
    reason = f"{n} nodes named {name} in the graph at start: one is not this run's ({why}); " \
        "find and stop it"
    record.errors.append(error("glyco_guard", None, reason))
    print(f"glyco-guard run: ERROR: {reason}", file=sys.stderr, flush=True)


RESERVE_BYTES = 4 << 20


def _reserve_space(out: Path) -> Path:
    """Hold 4 MiB of the output disk from the start: if the disk fills during the run, freeing it
    lets summary.json (status, errors) still be written — a run that fails must say so."""
    path = out / ".space_reserve"
    try:
        with open(path, "wb") as fh:
            fh.write(b"\0" * RESERVE_BYTES)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError:
        path.unlink(missing_ok=True)
    return path


def _no_rclpy_signals():
    """The supervisor handles SIGINT/SIGTERM itself (to write the summary), not rclpy."""
    from rclpy.signals import SignalHandlerOptions
    return SignalHandlerOptions.NO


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


