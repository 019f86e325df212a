"""The `glyco-guard` command line: experiments in process, the ROS 2 graph, and bag tools.

Each subcommand lives in its own module and is imported only when used, so `--help` stays fast and a
missing optional piece cannot break the others. A module registered here provides
`add_arguments(parser)` and `run(args) -> int`.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# experiment name -> module (in-process closed loops; each writes summary.json, PNGs, report.md)
EXPERIMENTS = {
    "openloop-vs-feedback": ("glyco_guard.experiments.openloop_vs_feedback",
                             "Figs. 7-8: open loop vs P feedback from the u = 1 steady state"),
    "fdsa-synthetic": ("glyco_guard.experiments.fdsa_synthetic",
                       "tune the FDSA adaptor and cost monitor on a synthetic noisy cost"),
    "intro": ("glyco_guard.experiments.intro",
              "Fig. 1: feedback only vs filter at theta = 0 and theta = 0.1"),
    "theta-sweep": ("glyco_guard.experiments.theta_sweep", "Fig. 5: average cost against theta"),
    "paper": ("glyco_guard.experiments.paper", "the case study: learn, monitor, change, re-learn"),
    "paper-literal": ("glyco_guard.experiments.paper_literal",
                      "the case study with the uncertainty exactly as printed"),
    "paper-robust": ("glyco_guard.experiments.paper_robust",
                     "the case study with the issue #14 options (robust FDSA, CUSUM monitor, mismatch estimate)"),
    "ceiling": ("glyco_guard.experiments.ceiling",
                "this plant's ceiling: oracle filter (true mismatch) and after-the-fact clip"),
}

# bag tool name -> module
BAG_COMMANDS = {
    "info": ("audit_recorder.cli", "topics, types, counts and time span of a bag"),
    "recover": ("audit_recorder.cli", "finalise a bag left by a killed recorder"),
    "verify": ("audit_recorder.cli", "check the tamper-evident hash chain of a bag"),
    "export": ("audit_recorder.cli", "export a bag to CSV: every field of every message (long) "
                                     "or one row per sample (wide)"),
    "check-summary": ("glyco_guard.run.audit", "check a run's summary.json and trajectory.csv "
                      "against its bag(s), per sample"),
}

# OPC UA tool name -> module
OPCUA_COMMANDS = {
    "cert": ("plant_gateway.certs", "a self-signed application certificate (DER) and key (PEM, 0600)"),
}


def _add_lazy(subparsers, name: str, module: str, help_text: str, prefix: str = "",
              chosen: tuple[str, ...] = ()) -> None:
    """Register `name`; import its module (for its arguments) only if argv chose it."""
    parser = subparsers.add_parser(name, help=help_text, description=help_text)
    parser.set_defaults(_module=module, _command=prefix + name)
    if (prefix + name).split() != list(chosen[:len((prefix + name).split())]):
        return
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:  # a piece not yet installed: say so when it is used
        parser.set_defaults(_import_error=f"{module}: {exc}")
        return
    if prefix == "bag ":
        mod.add_arguments(parser, name)
    else:
        mod.add_arguments(parser)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser for `argv`: every command is listed, but only the chosen one's module is imported
    (its arguments), so `glyco-guard --help` loads no solver, ROS or Dask (None: all, for docs)."""
    words = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")][:2]
    chosen = tuple(words)
    parser = argparse.ArgumentParser(
        prog="glyco-guard",
        description="Predictive modular constraint handling for G0 glycosylation in perfusion culture.")
    top = parser.add_subparsers(dest="command", required=True)

    exp = top.add_parser("experiment", help="run an in-process experiment",
                         description="Run an in-process experiment (same cores as the ROS 2 nodes).")
    exp_sub = exp.add_subparsers(dest="experiment", required=True)
    for name, (module, help_text) in EXPERIMENTS.items():
        _add_lazy(exp_sub, name, module, help_text, "experiment ", chosen)

    _add_lazy(top, "campaign", "glyco_guard.experiments.campaign",
              "the case study over many seeds/scenarios/variants as Dask tasks (resumable)", chosen=chosen)

    _add_lazy(top, "run", "glyco_guard.run.command",
              "run a scenario over ROS 2: every node its own process, lockstep or real time", chosen=chosen)
    _add_lazy(top, "serve", "glyco_guard.run.serve",
              "start some of a run's nodes on this host (multi-host: the run waits for them)", chosen=chosen)

    _add_lazy(top, "key", "glyco_guard.run.keys",
              "message-authentication key files: `key new PATH` (for run/serve --key-file)",
              chosen=chosen)

    _add_lazy(top, "plant-server", "glyco_guard.plant_server.cli",
              "a virtual DCS: an OPC UA server stepping the perfusion simulator in real time",
              chosen=chosen)
    opcua = top.add_parser("opcua", help="OPC UA tools", description="OPC UA tools.")
    opcua_sub = opcua.add_subparsers(dest="opcua_command", required=True)
    for name, (module, help_text) in OPCUA_COMMANDS.items():
        _add_lazy(opcua_sub, name, module, help_text, prefix="opcua ", chosen=chosen)

    bag = top.add_parser("bag", help="audit bag tools", description="Audit bag tools.")
    bag_sub = bag.add_subparsers(dest="bag_command", required=True)
    for name, (module, help_text) in BAG_COMMANDS.items():
        _add_lazy(bag_sub, name, module, help_text, prefix="bag ", chosen=chosen)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:    # argparse's usage error is 2; run and serve say 64 (exit_codes.py)
        words = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")][:1]
        if exc.code == 2 and words and words[0] in ("run", "serve"):
            from glyco_ros.exit_codes import EXIT_USAGE
            return EXIT_USAGE
        raise
    if getattr(args, "_import_error", None):
        print(f"glyco-guard {args._command}: not available ({args._import_error})", file=sys.stderr)
        return 2
    mod = importlib.import_module(args._module)
    if args._command.startswith("bag "):
        return int(mod.run(args, args._command.split()[1]) or 0)
    from glyco_guard.params.config import ConfigFileError
    try:
        return int(mod.run(args) or 0)
    except ConfigFileError as exc:  # a bad parameter file: one line naming file, node, key
        print(f"glyco-guard {args._command}: {exc}", file=sys.stderr)
        from glyco_ros.exit_codes import EXIT_USAGE
        return EXIT_USAGE if args._command in ("run", "serve") else 2


if __name__ == "__main__":
    sys.exit(main())
