"""Declare nested configuration trees as ROS 2 parameters and read them back (rclpy side only).

The cores take nested dicts (the YAML blocks); ROS 2 flattens a nested params file to dotted names
(`reactor.medium.Gln`). Every leaf is declared with a descriptor (description, read-only where a
change at run time would make the node lie about its model), typed from its default, so a wrongly
typed override fails at start with the parameter named.
"""
from __future__ import annotations

import math

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter


def _flatten(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def declare_tree(node: Node, tree: dict, prefix: str = "", read_only: bool = True,
                 description: str = "") -> None:
    """Declare every leaf of `tree` (defaults) under `prefix`; overrides come from --params-file."""
    for name, default in _flatten(tree, prefix).items():
        desc = ParameterDescriptor(description=description or name, read_only=read_only)
        declare(node, name, default, desc)


def declare(node: Node, name: str, default, descriptor: ParameterDescriptor):
    """declare_parameter that turns rclpy's type/range errors into one message naming the parameter."""
    try:
        return node.declare_parameter(name, default, descriptor)
    except (InvalidParameterTypeException, InvalidParameterValueException, TypeError) as exc:
        raise SystemExit(f"{node.get_name()}: parameter {name!r}: {exc}") from None


def read_tree(node: Node, prefix: str) -> dict:
    """The nested dict of every declared parameter below `prefix` (without it)."""
    out: dict = {}
    for name, param in node.get_parameters_by_prefix(prefix).items():
        cursor = out
        parts = name.split(".")
        for part in parts[:-1]:
            cursor = cursor.setdefault(part, {})
        cursor[parts[-1]] = param.value
    return out


def float_descriptor(description: str, lo: float | None = None, hi: float | None = None,
                     read_only: bool = False) -> ParameterDescriptor:
    d = ParameterDescriptor(description=description, read_only=read_only)
    if lo is not None and hi is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi))]
    return d


def int_descriptor(description: str, lo: int | None = None, hi: int | None = None,
                   read_only: bool = False) -> ParameterDescriptor:
    d = ParameterDescriptor(description=description, read_only=read_only)
    if lo is not None and hi is not None:
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    return d


def check_finite_double(param: Parameter) -> str | None:
    """Reason to reject a value for a double parameter (None if acceptable)."""
    if param.type_ != Parameter.Type.DOUBLE:
        return f"{param.name}: expected a double, got {param.type_.name}"
    if not math.isfinite(param.value):
        return f"{param.name}: must be finite, got {param.value}"
    return None
