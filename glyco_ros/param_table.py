"""The parameter table type every node package writes its node-only parameters in (plain Python).

Each package's `params.py` holds ONE table of what its node declares beyond its core dataclass
(watchdogs, modes, file paths): name -> Param(kind, default, range, description). The node declares
from it (`glyco_ros.ros_params.declare_table`, ranges included) and `glyco-guard`'s config check reads
the same table, so a name, default or range cannot drift between the node and the check.
"""
from __future__ import annotations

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

