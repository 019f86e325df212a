"""Declare nested configuration trees as ROS 2 parameters and read them back (rclpy side only).

The cores take nested dicts (the YAML blocks); ROS 2 flattens a nested params file to dotted names
(`reactor.medium.Gln`). Every leaf is declared with a descriptor (description, read-only where a
change at run time would make the node lie about its model), typed from its default, so a wrongly
typed override fails at start with the parameter named.
"""
from __future__ import annotations


from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from glyco_ros.param_table import CORE, Param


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


def descriptor_for(name: str, p: Param) -> ParameterDescriptor:
    """The ROS descriptor a table entry generates: description (+ the choices), read-only, range."""
    text = p.description or name
    if p.choices:
        text += f" (one of: {', '.join(map(str, p.choices))})"
    d = ParameterDescriptor(description=text, read_only=p.read_only,
                            dynamic_typing=p.kind == "float_or_list")
    if p.kind == "str_list":
        d.type = Parameter.Type.STRING_ARRAY.value
    if p.lo is not None and p.hi is not None:
        if p.kind == "float":
            d.floating_point_range = [FloatingPointRange(from_value=float(p.lo), to_value=float(p.hi))]
        elif p.kind == "int":
            d.integer_range = [IntegerRange(from_value=int(p.lo), to_value=int(p.hi), step=1)]
    return d


def declare_table(node: Node, table: dict[str, Param], core: dict | None = None, skip=()) -> None:
    """Declare every entry of a package's parameter table (`<pkg>/params.py`), ranges included.

    A CORE default is read from `core` (the core dataclass as a dict), so each default lives in one
    place; a value outside `choices` stops the node with the parameter named. `use_sim_time` is
    rclpy's own; `skip` names entries the node declares itself (their default depends on others)."""
    for name, p in table.items():
        if name == "use_sim_time" or name in skip:
            continue
        default = core[name] if p.default is CORE else p.default
        if p.kind == "float" and isinstance(default, int) and not isinstance(default, bool):
            default = float(default)
        if p.kind == "str_list":
            default = Parameter.Type.STRING_ARRAY if not default else list(default)
        declare(node, name, default, descriptor_for(name, p))
        if p.choices and node.get_parameter(name).value not in p.choices:
            raise SystemExit(f"{node.get_name()}: parameter {name!r}: must be one of "
                             f"{', '.join(map(str, p.choices))}, got {node.get_parameter(name).value!r}")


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
