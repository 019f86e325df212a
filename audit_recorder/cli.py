"""`glyco-guard bag info|recover|verify|export`: the audit bag tools (plain Python, no rclpy).

Registered by glyco_guard/cli.py, which calls `add_arguments(parser, name)` and `run(args, name)`.
Exit codes: 0 success / verified, 1 verification failed or bag unusable.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import bag_tools, hashchain, recover


def _read_key(path: str | None) -> bytes | None:
    return Path(path).read_bytes().strip() if path else None


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("bag", metavar="DIR", help="bag directory")
    if name in ("recover", "verify"):
        parser.add_argument("--key-file", help="HMAC key file, if the bag was recorded with one")
    if name == "verify":
        parser.add_argument("--expect-head", metavar="HEX",
                            help="chain head anchored elsewhere (diagnostics log, batch record)")
    if name == "export":
        parser.add_argument("--csv", required=True, metavar="OUT", help="CSV file to write")
        parser.add_argument("--format", choices=("long", "wide"), default="long",
                            help="long: one row per field of every message (default); wide: one "
                                 "row per sample, typed columns (below)")
        parser.formatter_class = argparse.RawDescriptionHelpFormatter
        parser.epilog = bag_tools.EXPORT_HELP


def run(args: argparse.Namespace, name: str) -> int:
    try:
        if name == "info":
            print(bag_tools.info(args.bag))
        elif name == "recover":
            print(recover.recover(args.bag, key=_read_key(args.key_file)).summary())
        elif name == "verify":
            result = hashchain.verify(args.bag, key=_read_key(args.key_file),
                                      expect_head=args.expect_head)
            print(result.message)
            return 0 if result.ok else 1
        elif name == "export":
            if args.format == "wide":
                n = bag_tools.export_wide(args.bag, args.csv)
                print(f"exported {n} samples (one row each) to {args.csv}")
            else:
                n = bag_tools.export_csv(args.bag, args.csv)
                print(f"exported {n} messages to {args.csv}")
        else:
            raise ValueError(f"unknown bag command {name!r}")
    except (OSError, ValueError, KeyError) as exc:
        print(f"bag {name}: {exc}", file=sys.stderr)
        return 1
    return 0
