"""`glyco-guard run --plant opcua --tag-map FILE`: which process is the plant node of the run.

`sim` (default) starts the simulator node; `opcua` starts the OPC UA gateway (plant_gateway/node.py)
under the same node name, so the filter's plant pin, the recorder and readiness are unchanged. The
tag map is checked before any node starts (its error names file and field); a real plant steps in
real time, so `--mode realtime` is required.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

GATEWAY_MODULE = "plant_gateway.node"


class PlantOptionError(ValueError):
    """Plant options that cannot run (a usage error)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--plant", choices=("sim", "opcua"), default="sim",
                        help="the plant: the simulator (sim) or a DCS over OPC UA (opcua: --tag-map, "
                             "--mode realtime)")
    parser.add_argument("--tag-map", default=None, metavar="FILE",
                        help="--plant opcua: the OPC UA tag map (e.g. config/opcua_tag_map.yaml)")
    parser.add_argument("--read-only", action="store_true",
                        help="--plant opcua: dry run; read and publish the plant's values, never write "
                             "a setpoint or heartbeat")
    parser.add_argument("--opcua-allow-insecure", action="store_true",
                        help="--plant opcua: accept a tag map with security policy None (loudly logged)")


def check(args) -> None:
    """Raise PlantOptionError if these options cannot run."""
    why = _why_not(args)
    if why:
        raise PlantOptionError(why)


def _why_not(args) -> str | None:
    if getattr(args, "plant", "sim") != "opcua":
        if args.tag_map or args.read_only or args.opcua_allow_insecure:
            return "--tag-map, --read-only and --opcua-allow-insecure need --plant opcua"
        return None
    if args.mode != "realtime":
        return "--plant opcua needs --mode realtime (a reactor cannot be paused in lockstep)"
    if not args.tag_map:
        return "--plant opcua needs --tag-map FILE"
    from plant_gateway.tag_map import TagMapError, load
    try:
        tags = load(args.tag_map)
    except TagMapError as exc:
        return str(exc)
    if tags.security.insecure and not args.opcua_allow_insecure:
        return (f"{tags.path}: security.policy None: unsigned and unencrypted setpoints; refused "
                "without --opcua-allow-insecure")
    return None


def child_argv(args, ros_args: list[str]) -> list[str]:
    """The gateway's command line (its own parameters on top of the run's perfusion_sim block)."""
    flag = lambda b: "true" if b else "false"  # noqa: E731
    return [sys.executable, "-m", "glyco_ros.node_launcher", GATEWAY_MODULE] + ros_args + [
        "-p", f"tag_map:={Path(args.tag_map).resolve()}", "-p", f"read_only:={flag(args.read_only)}",
        "-p", f"allow_insecure:={flag(args.opcua_allow_insecure)}"]
