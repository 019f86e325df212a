"""The run's message-authentication key (glyco_ros/message_auth.py), and `glyco-guard key new PATH`.

`glyco-guard run` on one host makes a random 32-byte key per run (`RunKey`): a 0600 file in a
private 0700 temporary directory (never in the run folder, the bag, params.yaml, a command line or
a log), handed to the nodes that sign or verify as a path in $GLYCO_GUARD_KEY_FILE, and removed
with its directory when the run ends. With nodes on other hosts the run and `glyco-guard serve`
use one shared key file instead (`--key-file`, made with `glyco-guard key new PATH`, copied to the
other host by the operator: docs/deployment.md), and a freshness window bounds replays across runs.
"""
from __future__ import annotations

import argparse
import atexit
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path

from glyco_ros.message_auth import (ENV_AUTH, ENV_KEY_FILE, ENV_MAX_AGE, AuthSettings, KeyFileError,
                                    read_key_file, settings_from_env, write_key_file)

# the nodes that sign or verify: the controller and the recorder never get the key
KEYED_NODES = ("perfusion_sim", "safety_filter", "margin_adaptor")


class RunKey:
    """The key of one run: its own (per-run, in a private temporary directory) or a shared file."""

    def __init__(self, shared_file: str | None = None, environ=None) -> None:
        self._dir = None
        environ = os.environ if environ is None else environ
        if not shared_file and environ.get(ENV_AUTH, "").lower() == "off":
            # explicit only (benchmarks, debugging): said on the console and in summary.json
            self.path, self.settings = None, AuthSettings(None, f"${ENV_AUTH}=off")
            print(f"glyco-guard: WARNING: MESSAGE AUTHENTICATION OFF (${ENV_AUTH}=off): any process "
                  "on the domain can pose as the run's nodes", file=sys.stderr, flush=True)
        elif shared_file:
            self.path = Path(shared_file)
            self.settings = settings_from_env({ENV_KEY_FILE: str(self.path),
                                               ENV_MAX_AGE: os.environ.get(ENV_MAX_AGE, "600")})
        else:
            self._dir = Path(tempfile.mkdtemp(prefix="glyco-guard-key-"))   # mode 0700
            self.path = write_key_file(self._dir / "run.key")
            # a key of this run alone: another run's message fails the MAC, no window needed
            self.settings = AuthSettings(read_key_file(self.path), "this run's own key", math.inf)
            atexit.register(self.close)      # also if the run fails before its own cleanup

    def env(self, base: dict, name: str) -> dict:
        """`base` for node `name`: the key file's path for the nodes that sign or verify, for the
        others none (and never GLYCO_GUARD_AUTH=off from the caller's shell)."""
        env = {k: v for k, v in base.items() if k not in (ENV_KEY_FILE, ENV_AUTH, ENV_MAX_AGE)}
        if name in KEYED_NODES and self.path is None:
            env[ENV_AUTH] = "off"
        elif name in KEYED_NODES:
            env[ENV_KEY_FILE] = str(self.path)
            env[ENV_MAX_AGE] = str(self.settings.max_age_s)
        return env

    @property
    def describe(self) -> str:
        """For summary.json: how the run authenticated (never the key or its path)."""
        return f"on ({self.settings.source})" if self.settings.enabled else \
            f"OFF ({self.settings.source})"

    def close(self) -> None:
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None


def shared_key_file(args) -> str | None:
    """--key-file, else $GLYCO_GUARD_KEY_FILE, else None."""
    return getattr(args, "key_file", None) or os.environ.get(ENV_KEY_FILE) or None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=("new",), help="new: write a new random key")
    parser.add_argument("path", help="the key file to create (mode 0600; an existing file is kept)")


def run(args) -> int:
    try:
        path = write_key_file(args.path)
    except FileExistsError:
        print(f"glyco-guard key: {args.path} exists; not overwritten (remove it to rotate)",
              file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"glyco-guard key: {args.path}: {exc.strerror}", file=sys.stderr)
        return 2
    print(f"glyco-guard key: wrote {path} (mode 0600); give it to `run`/`serve` with --key-file "
          f"or ${ENV_KEY_FILE}; copy it only over an authenticated channel (docs/deployment.md)")
    return 0


__all__ = ["RunKey", "KeyFileError", "shared_key_file", "KEYED_NODES"]
