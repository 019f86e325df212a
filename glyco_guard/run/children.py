"""`glyco-guard run`, step 2: the run's node processes, started here and restarted when they die.

Supervision like a service manager: a node that dies is restarted (`--respawn-limit` times per node;
the adaptor resumes from its state file, the filter restarts cold, a restarted recorder writes a new
bag folder) while the plant applies its certified fallback; the plant itself is never restarted (its
death fails the run), nor a node that refused its state (the same file would be read again).
"""
from __future__ import annotations

import json
import shlex
import sys

from glyco_guard.proc.graph_names import MODULES, NAMESPACE
from glyco_guard.proc.supervision import Child, fatal_line
from glyco_guard.run import controller_naming, plant_option
from glyco_guard.run.record import error
from glyco_ros.exit_codes import EXIT_REFUSED

RESPAWNABLE = ("controller", "safety_filter", "margin_adaptor", "audit_recorder")


class Children:
    """The node processes this host starts (`running`: name -> Child) and the results of those that
    ended (`results`: "name#restart" or name -> Child.stop() result)."""

    def __init__(self, plan, env: dict):
        self.plan, self.env = plan, env
        self.ros_args = ["--ros-args", "--params-file", str(plan.params_path), "-r", f"__ns:={NAMESPACE}"]
        self.running: dict[str, Child] = {}
        self.results: dict = {}
        self.pids: dict[str, int] = {}

    def argv_of(self, name: str, restart: int = 0) -> list[str]:
        args, ros_args = self.plan.args, self.ros_args
        if name == "controller" and args.controller_cmd:
            # the child IS the trusted node, whatever it calls itself (its own namespace too)
            return shlex.split(args.controller_cmd) + ros_args[:3] + \
                (controller_naming.child_remaps(self.plan.trusted) or ros_args[3:]) + \
                [a for r in args.controller_remap for a in ("-r", r)]
        if name == "perfusion_sim" and args.plant == "opcua":     # the DCS is the plant
            return plant_option.child_argv(args, ros_args)
        argv = [sys.executable, "-m", "glyco_ros.node_launcher", MODULES[name]] + ros_args
        if name == "audit_recorder":
            bag = self.plan.out / ("bag" if restart == 0 else f"bag.{restart}")
            self.plan.record.bags.append(str(bag))
            argv += ["-p", f"output_dir:={bag}"]
        return argv

    def start(self, name: str, restart: int = 0) -> None:
        argv = self.argv_of(name, restart)
        log = self.plan.out / "logs" / (f"{name}.log" if restart == 0 else f"{name}.{restart}.log")
        self.running[name] = Child(argv, env=self.plan.run_key.env(self.env, name), log_path=log,
                                   defer_sigint=argv[2:3] == ["glyco_ros.node_launcher"])
        self.pids[name] = self.running[name].pid
        (self.plan.out / "pids.json").write_text(json.dumps(self.pids) + "\n")   # for operators and fault tests

    def start_local(self) -> None:
        """Every node of the run that this host starts (the others: `glyco-guard serve`)."""
        for name in self.plan.names:
            if name not in self.plan.remote:
                self.start(name)
        if self.plan.args.controller_cmd:
            print(controller_naming.console_line(self.plan.args.controller_cmd, self.plan.trusted), flush=True)

    def restart_the_dead(self, node) -> None:
        """Restart each node that exited (RuntimeError: one that may not be, or has used its restarts)."""
        record, limit = self.plan.record, self.plan.args.respawn_limit
        for name, child in list(self.running.items()):
            code = child.poll()
            if code is None:
                continue
            self.results.setdefault(f"{name}#{record.restarts.get(name, 0)}", child.stop())
            n, k = record.restarts.get(name, 0), record.latest_sample
            if code == EXIT_REFUSED:     # it refused its state file: a restart reads it again
                raise RuntimeError(f"node {name} refused to start (exit code {code}) at sample "
                                   f"{k}: {fatal_line(child.log_path)}; not "
                                   "restarted (the same file would be read again)")
            if name not in RESPAWNABLE:
                raise RuntimeError(f"node {name} died with exit code {code} at sample "
                                   f"{k} (log: {child.log_path}); the plant is not "
                                   "restarted")
            if n >= limit:
                raise RuntimeError(f"node {name} died with exit code {code} at sample "
                                   f"{k} after {n} restart(s) (log: {child.log_path})")
            record.restarts[name] = n + 1
            record.errors.append(error(name, k, f"died with exit code {code}; restart {n + 1} of {limit}"))
            print(f"glyco-guard run: node {name} died (exit code {code}) at sample "
                  f"{k}; restarting it ({n + 1}/{limit})", file=sys.stderr, flush=True)
            if name == "controller":     # a respawned controller is always re-pinned
                node.controller_respawned(n + 1)
            self.start(name, n + 1)
