"""`glyco-guard serve --nodes safety_filter,margin_adaptor --scenario S --domain D --discovery ...`:
the nodes of one run that live on this host, kept alive as `glyco-guard run` keeps its own.

Why a command of its own: on a second host there is no supervisor (the plant's host runs it and
waits for these nodes over the network), but the nodes still need the run's merged parameters (the
same params.yaml `run` writes, from the same scenario, --config files, mode, seed and samples; the
host-local paths, such as the adaptor's state file and the recorder's bag, under this host's --out),
restarts within the same limits, and a clean stop. SIGTERM/SIGINT (systemd, Ctrl-C) stop the nodes
(SIGINT, wait, SIGTERM, wait, SIGKILL) and write DIR/summary.json; exit codes as `run`'s
(glyco_ros/exit_codes.py): 130/143 stopped by that signal (summary.json's status says ok or
degraded), 2 failed (a node died more often than --respawn-limit allows), 64 bad usage. One serve per run: a filter that has seen sample k
ignores a new run's sample 0 (indices only go up), so start it with the run and stop it after.
"""
from __future__ import annotations

import argparse
import json
import resource
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import yaml

from glyco_guard.live import view as live_view
from glyco_guard.run import controller_naming, keys, multihost, output as run_output
from glyco_guard.params.config import DEFAULT_SCENARIO, ConfigFileError, load_config, scenario_file
from glyco_guard.proc.graph_names import MODULES, NAMESPACE, NODES
from glyco_guard.proc.supervision import Child, fatal_line, ros_env
from glyco_ros.param_table import MODE
from glyco_ros.exit_codes import EXIT_FAILED, EXIT_REFUSED, EXIT_USAGE, epilog, exit_for_signal

SERVABLE = tuple(n for n in NODES if n != "perfusion_sim")   # the plant runs on the supervisor's host


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO, help="the run's scenario (config/<name>.yaml)")
    parser.add_argument("--config", action="append", default=[], help="the run's extra parameter file(s)")
    parser.add_argument("--samples", type=int, default=None, help="as given to the run")
    parser.add_argument("--seed", type=int, default=None, help="as given to the run")
    parser.add_argument("--mode", choices=MODE.choices, default=MODE.default)
    parser.add_argument("--time-scale", type=float, default=1.0, help="as given to the run")
    parser.add_argument("--domain", type=int, default=None, metavar="D",
                        help="the run's ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID; required either way)")
    parser.add_argument("--out", default=None,
                        help="folder for params.yaml, logs, state, summary.json (default "
                             "runs/serve-<UTC time>); new or empty")
    parser.add_argument("--force", action="store_true", help="reuse a non-empty --out (see run)")
    parser.add_argument("--respawn-limit", type=int, default=3,
                        help="restarts allowed per node before serve fails; 0 = none")
    parser.add_argument("--quiet", action="store_true")
    controller_naming.add_argument(parser)      # as given to the run: the filter here trusts it
    multihost.add_arguments(parser, serve=True)
    live_view.add_arguments(parser)
    parser.epilog = epilog()
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.error = lambda message: parser.exit(   # bad usage: EX_USAGE, as the epilog says
        EXIT_USAGE, f"{parser.format_usage()}{parser.prog}: error: {message}\n")


class _Stop(Exception):
    pass


def _raise_stop(signum, _frame):
    raise _Stop(signal.Signals(signum).name)


USAGE_ERRORS = (ConfigFileError, multihost.MultiHostError, run_output.OutputDirError,
                run_output.DomainError, keys.KeyFileError, controller_naming.ControllerNameError)


@dataclass
class _Request:
    """What the command line asks for, each part checked before anything starts."""
    cfg: dict
    nodes: list
    disc: object            # multihost.parse_discovery's result
    domain: int
    source: str             # where the domain came from (--domain or $ROS_DOMAIN_ID)
    run_key: keys.RunKey
    out: Path


def _request(args) -> _Request:
    """The checked request; raises one of USAGE_ERRORS naming the option or file."""
    cfg = load_config(scenario_file(args.scenario), *args.config)
    nodes = multihost.parse_nodes(args.nodes, SERVABLE) if args.nodes else None
    if nodes is None:
        raise multihost.MultiHostError(f"--nodes is required, e.g. --nodes safety_filter,"
                                       f"margin_adaptor (choose from {','.join(SERVABLE)})")
    disc = multihost.parse_discovery(args.discovery)
    controller_naming.trusted_fqn(args.controller_node, NAMESPACE)     # a bad name: refused here
    domain, source = run_output.requested_domain(args.domain)
    if domain is None:
        raise run_output.DomainError("--domain D is required: the run's ROS_DOMAIN_ID "
                                     "(printed by `glyco-guard run`)")
    key_file = keys.shared_key_file(args)
    if not key_file:
        raise keys.KeyFileError("--key-file PATH is required: the key file the run uses "
                                "(`glyco-guard run --key-file`; `glyco-guard key new PATH` makes one)")
    run_key = keys.RunKey(key_file)        # refused here, naming the file, if unusable
    default_out = f"runs/serve-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
    out = run_output.prepare_out(args.out or default_out, force=args.force)
    return _Request(cfg, nodes, disc, domain, source, run_key, out)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


class _Nodes:
    """The served node processes: started, restarted within --respawn-limit, stopped, and their
    account (restarts, errors, every process that ended) for summary.json."""

    def __init__(self, req: _Request, env: dict, ros_args: list[str], respawn_limit: int):
        self.req, self.env, self.ros_args, self.respawn_limit = req, env, ros_args, respawn_limit
        self.children: dict[str, Child] = {}
        self.restarts: dict[str, int] = {}
        self.errors: list[dict] = []
        self.ended: dict[str, dict] = {}

    def start(self, name: str, n: int = 0) -> None:
        out = self.req.out
        argv = [sys.executable, "-m", "glyco_ros.node_launcher", MODULES[name]] + self.ros_args
        if name == "audit_recorder":
            argv += ["-p", f"output_dir:={out / ('bag' if n == 0 else f'bag.{n}')}"]
        log = out / "logs" / (f"{name}.log" if n == 0 else f"{name}.{n}.log")
        self.children[name] = Child(argv, env=self.req.run_key.env(self.env, name), log_path=log,
                                    defer_sigint=True)
        (out / "pids.json").write_text(json.dumps({k: c.pid for k, c in self.children.items()}) + "\n")

    def _record(self, name: str, res) -> None:
        self.ended[f"{name}#{self.restarts.get(name, 0)}"] = {
            "exit_code": res.returncode, "stopped_by": res.signal, "peak_rss_mb": _mb(res.peak_rss_kib)}

    def restart_dead(self) -> None:
        """Restart every node that died; RuntimeError when one may not be restarted."""
        for name, child in list(self.children.items()):
            code = child.poll()
            if code is None:
                continue
            self._record(name, child.stop())
            n = self.restarts.get(name, 0)
            if code == EXIT_REFUSED:      # it refused its state file: a restart reads it again
                del self.children[name]
                raise RuntimeError(f"node {name} refused to start (exit code {code}): "
                                   f"{fatal_line(child.log_path)}; not restarted")
            if n >= self.respawn_limit:
                del self.children[name]
                raise RuntimeError(f"node {name} died with exit code {code} after {n} restart(s) "
                                   f"(log: {child.log_path})")
            self.restarts[name] = n + 1
            self.errors.append({"node": name, "time": _now(),
                                "reason": f"died with exit code {code}; restart {n + 1} of "
                                          f"{self.respawn_limit}"})
            print(f"glyco-guard serve: node {name} died (exit code {code}); restarting it "
                  f"({n + 1}/{self.respawn_limit})", file=sys.stderr, flush=True)
            self.start(name, n + 1)

    def stop_all(self) -> None:
        for name, child in self.children.items():
            self._record(name, child.stop(timeout=10.0))


def _node_env(req: _Request, gen: dict) -> tuple[dict, list[str]]:
    """(the nodes' environment, their --ros-args), with the run's params.yaml written to --out."""
    params_path = req.out / "params.yaml"
    params_path.write_text(yaml.safe_dump(json.loads(json.dumps(gen["file"])), sort_keys=False))
    env = multihost.discovery_env(ros_env(req.domain, log_dir=req.out / "logs" / "ros"), req.disc)
    env["RMW_IMPLEMENTATION"] = env.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    return env, ["--ros-args", "--params-file", str(params_path), "-r", f"__ns:={NAMESPACE}"]


def _serve(args, req: _Request, env: dict, nodes: _Nodes) -> tuple[str | None, int, dict | None]:
    """Keep the nodes alive until a signal or a failure: (stopped_by, exit code, live view stats)."""
    exit_code, stopped_by, live, live_stats = 0, None, None, None
    previous = {sig: signal.signal(sig, _raise_stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        live = live_view.start_for_run(args, req.domain, NAMESPACE, req.cfg, req.out, env,   # --live
                                       records_here="audit_recorder" in req.nodes,
                                       prog="glyco-guard serve")
        for name in req.nodes:
            nodes.start(name)
        while True:
            time.sleep(0.2)
            nodes.restart_dead()
    except _Stop as exc:
        stopped_by = str(exc)
    except RuntimeError as exc:
        nodes.errors.insert(0, {"node": "glyco_guard", "time": _now(), "reason": str(exc)})
        print(f"glyco-guard serve: {exc}", file=sys.stderr, flush=True)
        exit_code = EXIT_FAILED
    finally:
        for sig in previous:
            signal.signal(sig, signal.SIG_IGN)      # a second signal must not cut the stop short
        nodes.stop_all()
        if live is not None:
            live_stats = live.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return stopped_by, exit_code, live_stats


def run(args) -> int:
    from glyco_guard.run.plan import node_params
    try:
        req = _request(args)
    except USAGE_ERRORS as exc:
        print(f"glyco-guard serve: {exc}", file=sys.stderr)
        return EXIT_USAGE
    gen = node_params(req.cfg, SimpleNamespace(seed=args.seed, samples=args.samples, mode=args.mode,
                                               time_scale=args.time_scale,
                                               controller_node=args.controller_node), req.out)
    if "margin_adaptor" in req.nodes and not gen["adaptor"]:
        print(f"glyco-guard serve: scenario {args.scenario} runs without the adaptor; drop "
              "margin_adaptor from --nodes", file=sys.stderr)
        return EXIT_USAGE
    env, ros_args = _node_env(req, gen)
    nodes = _Nodes(req, env, ros_args, args.respawn_limit)
    print(f"glyco-guard serve: {','.join(req.nodes)} on ROS_DOMAIN_ID={req.domain} (from {req.source}), "
          f"discovery {req.disc}, {args.mode}; logs in {req.out / 'logs'}", flush=True)
    t0 = time.monotonic()
    stopped_by, exit_code, live_stats = _serve(args, req, env, nodes)
    restarts, errors, ended = nodes.restarts, nodes.errors, nodes.ended
    summary = {"command": "serve", "nodes": list(req.nodes), "scenario": args.scenario, "mode": args.mode,
               "seed": gen["seed"], "samples": gen["samples"], "ros_domain_id": req.domain,
               "discovery": str(req.disc), "stopped_by": stopped_by, "restarts": restarts,
               "errors": errors, "processes": ended, "live_view": live_stats,
               # peak RSS per process, this supervisor's too (as `glyco-guard run` reports it)
               "max_rss_mb": dict({n: p["peak_rss_mb"] for n, p in ended.items()},
                                  supervisor=_mb(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)),
               "wall_s": round(time.monotonic() - t0, 2),
               "status": "failed" if exit_code else ("degraded" if errors else "ok")}
    (req.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"glyco-guard serve: {summary['status'].upper()}: stopped by {stopped_by or 'a failure'} "
          f"after {summary['wall_s']} s, restarts {restarts or 0}; wrote {req.out}", flush=True)
    return exit_code or (exit_for_signal(stopped_by) if stopped_by else 0)


def _mb(kib: int | None) -> float | None:
    return None if kib is None else round(kib / 1024, 1)
