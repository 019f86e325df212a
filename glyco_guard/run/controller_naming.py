"""Which node the filter trusts for `u_desired`: `--controller-node NAME` (run and serve), one place.

Why: the trusted controller is named by configuration, not by convention. A plain name is in the
run's namespace, a name with a leading / is fully qualified, '' is trust on first use (the first
sole publisher of u_desired). A `--controller-cmd` child is handed `-r __node:= -r __ns:=` with the
rest of its `--ros-args`, so it IS the trusted node whatever it calls itself. Plain Python.
"""
from __future__ import annotations

import argparse
import re

DEFAULT = "controller"
_PART = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class ControllerNameError(ValueError):
    """A --controller-node value that is not a ROS node name; the message is one line."""


def add_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--controller-node", default=DEFAULT, metavar="NAME",
                        help="the node the filter trusts for u_desired (default: controller): a plain "
                             "name is in /perfusion, /ns/name is fully qualified, '' = trust on first "
                             "use (the first sole publisher); a --controller-cmd child is started as "
                             "this node, with --nodes the run waits for it")


def trusted_fqn(name: str, namespace: str) -> str | None:
    """The fully-qualified name trusted for `name` (None: trust on first use); a bad name raises."""
    name = name.strip()
    if not name:
        return None
    fqn = name if name.startswith("/") else f"{namespace.rstrip('/')}/{name}"
    parts = fqn.split("/")[1:]
    if not parts or not all(_PART.fullmatch(p) for p in parts):
        raise ControllerNameError(
            f"--controller-node {name!r}: not a ROS node name (letters, digits and _, not starting "
            "with a digit; /ns/name for a fully qualified one; '' for trust on first use)")
    return fqn


def split(fqn: str) -> tuple[str, str]:
    """(namespace, base name) of a fully-qualified node name: '/perfusion/my_pi' -> ('/perfusion', 'my_pi')."""
    ns, _, base = fqn.rpartition("/")
    return ns or "/", base


def child_remaps(fqn: str | None) -> list[str]:
    """The `--ros-args` remaps that make a child the node `fqn` (none under trust on first use)."""
    if fqn is None:
        return []
    ns, base = split(fqn)
    return ["-r", f"__node:={base}", "-r", f"__ns:={ns}"]


def console_line(cmd: str, fqn: str | None) -> str:
    """What the run says about the controller it starts (issue #25: the name is never a surprise)."""
    if fqn is None:
        return (f"glyco-guard run: controller: `{cmd}` started under its own name; the filter trusts "
                "the first sole publisher of u_desired (trust on first use: --controller-node '')")
    return f"glyco-guard run: controller: `{cmd}` started as {fqn}, the node the filter trusts for u_desired"
