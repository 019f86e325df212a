"""The parameter table type every node package writes its node-only parameters in (plain Python).

Each package's `params.py` holds ONE table of what its node declares beyond its core dataclass
(watchdogs, modes, file paths): name -> Param(kind, default, range, description). The node declares
from it (`glyco_ros.ros_params.declare_table`, ranges included) and `glyco-guard`'s config check reads
the same table, so a name, default or range cannot drift between the node and the check. A core
whose fields the table covers (CORE entries) checks them with `check` on the same entries, so each
range is written once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

CORE = object()   # default: the core dataclass's (the entry only adds the node's range)


@dataclass(frozen=True)
class Param:
    """kind: float | int | bool | str | str_list | float_or_list | number (int or float: read by
    glyco-guard itself, never by a ROS node, so no ROS typing applies)."""

    kind: str
    default: object = None
    lo: float | None = None
    hi: float | None = None
    choices: tuple = ()
    read_only: bool = True
    description: str = ""


SEED = Param("int", 0, 0, 2**31 - 1, description="seed; each node derives its own stream from it")
USE_SIM_TIME = Param("bool", False, description="rclpy: use /clock")
MODE = Param("str", "lockstep", choices=("lockstep", "realtime"),
             description="lockstep (sim time, waits for u_applied) or realtime")

# keys a `/**` block may set (they reach every node's block)
WILDCARD = {"seed": SEED, "use_sim_time": USE_SIM_TIME}



def _is_float(v) -> bool:
    return isinstance(v, float)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


KINDS = {
    "float": (_is_float, "a float"),
    "int": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "str": (lambda v: isinstance(v, str), "a string"),
    "str_list": (lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
                 "a list of strings"),
    "float_or_list": (lambda v: _is_float(v) or (isinstance(v, list) and bool(v)
                                                 and all(_is_float(x) for x in v)),
                      "a float or a non-empty list of floats"),
    "number": (_is_number, "a number"),
}


def check(p: Param, value, where: str, ros_typed: bool = True):
    """`value` if it is of p's kind, finite, within [lo, hi] and among the choices, else ValueError
    "<where>: must be ...". ros_typed: a float entry refuses an integer, as a ROS 2 double
    parameter does (the params file); without it (a core built from a dict) an integer is a float."""
    if not ros_typed and p.kind == "float" and _is_number(value):
        value = float(value)
    test, what = KINDS[p.kind]
    if not test(value):
        hint = ""
        if p.kind in ("float", "float_or_list") and _is_number(value):
            hint = f" (ROS 2 does not convert an integer: write {float(value)!r})"
        raise ValueError(f"{where}: must be {what}{hint}, got {value!r}")
    for v in value if isinstance(value, list) else [value]:
        if _is_number(v) and not math.isfinite(v):
            raise ValueError(f"{where}: must be finite, got {value!r}")
        if _is_number(v) and ((p.lo is not None and v < p.lo) or (p.hi is not None and v > p.hi)):
            bounds = f"in [{p.lo}, {p.hi}]" if p.hi is not None else f">= {p.lo}"
            raise ValueError(f"{where}: must be {bounds}, got {value!r}")
    if p.choices and value not in p.choices:
        raise ValueError(f"{where}: must be one of {list(p.choices)}, got {value!r}")
    return value
