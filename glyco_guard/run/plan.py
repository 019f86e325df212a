"""`glyco-guard run`, step 1: from the command line to a plan (checked config, output folder, params
file, events, which nodes start here, the run's key); nothing of ROS is started yet.

Every refusal here is a usage error (EX_USAGE) or a refused resume state (EX_CONFIG), printed as one
line naming what is wrong, before any process exists.
"""
from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import yaml

from glyco_guard.params.config import ConfigFileError, load_config, scenario_file
from glyco_guard.params.scenario_events import Event
from glyco_guard.proc.graph_names import NAMESPACE, NODES
from glyco_guard.run import controller_naming, keys, multihost, output as run_output, resume as run_resume, \
    plant_option, sample_log
from glyco_guard.run.record import RunRecord
from glyco_guard.run.sample_log import SampleLog
from glyco_ros.exit_codes import EXIT_REFUSED, EXIT_USAGE
from glyco_ros.graph_topics import U_DESIRED_TYPES, u_desired_type_of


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


RESUMED_ARGS = ("scenario", "config", "samples", "seed", "mode", "time_scale", "no_record",
                "controller_cmd", "controller_remap", "controller_node", "respawn_limit", "tick_timeout",
                "controller_type", "answer_settle")


def _resume_args(args) -> str | None:
    """Fill `args` from the stopped (or killed) run in args.resume (resume.py); returns an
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


@dataclass
class RunPlan:
    """What a run is, decided before any process starts."""
    args: object
    cfg: dict
    gen: dict                 # node_params(): seed, samples, adaptor, the params-file content
    out: Path
    command: dict             # the arguments a --resume repeats (also summary.json's `command`)
    reserve: Path             # the disk space held for the summary (_reserve_space)
    params_path: Path
    events: list
    names: list               # the nodes of this run
    remote: list              # ... of which other hosts start (`glyco-guard serve`)
    record: RunRecord
    run_key: object           # keys.RunKey
    requested: int | None     # the domain asked for, and where that came from
    domain_source: str
    disc: object              # multihost discovery settings
    trusted: str | None       # the controller's fully qualified name (None: trust on first use)
    resume: object            # resume.ResumePlan of --resume, else None

    @property
    def samples(self) -> int:
        return self.gen["samples"]

    @property
    def adaptor(self) -> bool:
        return self.gen["adaptor"]

    @property
    def records_here(self) -> bool:
        return "audit_recorder" in self.names and "audit_recorder" not in self.remote


def _refused(why) -> int:
    print(f"glyco-guard run: {why}", file=sys.stderr)
    return EXIT_USAGE


def make_plan(args) -> RunPlan | int:
    """The run's plan, or the exit code of a refusal (printed)."""
    if args.resume:
        why = _resume_args(args)
        if why:     # the state to resume from is refused (sysexits' EX_CONFIG, as a node's refusal)
            print(f"glyco-guard run: {why}", file=sys.stderr)
            return EXIT_REFUSED
    elif not args.out:
        return _refused("give --out DIR (or --resume DIR)")
    try:
        cfg = load_config(scenario_file(args.scenario), *args.config)
    except ConfigFileError as exc:
        return _refused(exc)
    try:
        requested, domain_source = run_output.requested_domain(args.domain)
        local_nodes = multihost.parse_nodes(args.nodes)
        _check_controller_type(args, cfg, local_nodes)
        plant_option.check(args)
        disc = multihost.parse_discovery(args.discovery)
        trusted = controller_naming.trusted_fqn(args.controller_node, NAMESPACE)
        if args.controller_cmd and "controller" not in local_nodes:
            raise multihost.MultiHostError("--controller-cmd starts the controller on this host: "
                                           "keep controller in --nodes (or drop --controller-cmd)")
        out = run_output.prepare_out(args.out, force=args.force)
    except (run_output.OutputDirError, run_output.DomainError, multihost.MultiHostError,
            ControllerTypeError, controller_naming.ControllerNameError, plant_option.PlantOptionError) as exc:
        return _refused(exc)
    reserve = _reserve_space(out)
    gen = node_params(cfg, args, out)
    command = dict({k: getattr(args, k) for k in RESUMED_ARGS}, total_samples=gen["samples"])
    run_resume.write_run_file(out, command, gen["adaptor"])     # for --resume if we are killed
    resume = getattr(args, "resume_plan", None)
    if resume is not None and resume.point is not None:
        from perfusion_sim.resume_point import write_resume_point
        write_resume_point(out / run_resume.PLANT_RESUME_FILE, resume.point)
    params_path = out / "params.yaml"
    params_path.write_text(yaml.safe_dump(json.loads(json.dumps(gen["file"])), sort_keys=False))
    try:
        events = [Event.from_dict(e, f"scenario.events[{i}]")
                  for i, e in enumerate(cfg["scenario"].get("events", []) or [])]
    except ValueError as exc:
        return _refused(exc)
    names = [n for n in NODES if (gen["adaptor"] or n != "margin_adaptor") and
             (not args.no_record or n != "audit_recorder")]
    remote = multihost.remote_nodes(local_nodes, names)     # started by `glyco-guard serve` elsewhere
    record = RunRecord(samples=SampleLog(out / sample_log.FILE))   # per-sample data: streamed
    run_key = _run_key(args, remote)
    if isinstance(run_key, str):
        return _refused(run_key)
    return RunPlan(args=args, cfg=cfg, gen=gen, out=out, command=command, reserve=reserve,
                   params_path=params_path, events=events, names=names, remote=remote, record=record,
                   run_key=run_key, requested=requested, domain_source=domain_source, disc=disc,
                   trusted=trusted, resume=resume)


def _run_key(args, remote) -> keys.RunKey | str:
    """The key: this run's own, or the shared file the other hosts' `serve` uses (str: why not)."""
    try:
        # a controller elsewhere signs nothing the graph checks (u_desired is pinned by name): a
        # user's own controller started by hand needs no key file
        keyed = [n for n in remote if n != "controller"]
        if keyed and not keys.shared_key_file(args):
            raise keys.KeyFileError(
                f"nodes on other hosts ({', '.join(keyed)}) need the key they share with this "
                "run: --key-file PATH (the file given to `glyco-guard serve --key-file`; "
                "`glyco-guard key new PATH` makes one)")
        return keys.RunKey(keys.shared_key_file(args) if keyed else args.key_file)
    except (keys.KeyFileError, OSError) as exc:
        return str(exc)
