"""Check parameter files before any node starts: unknown keys, wrong types, out-of-range values.

Why here and not in the nodes: a ROS 2 node silently ignores a parameter it never declares
(`horizn: 5` just leaves the horizon at 3), and a wrongly typed one kills the node seconds into
start-up with a message in its log. `validate()` names file, node and key in one line instead.

Sources, none of them a copy: the key tree and leaf types come from the cores' config dataclasses
(`param_schema.core_trees`, the same defaults the nodes declare) plus the one table per node of
node-only parameters (`param_schema.NODE_EXTRAS`); ranges and cross-field rules come from the cores'
own `from_dict` validators, run on the files merged so far, so a value is blamed on the first file
after which the merged configuration is invalid.

Types follow ROS 2: a node's double parameter does not accept an integer (`deadline_ms: 50`), so
that is an error; the `scenario` block is read by glyco-guard alone and takes either.
"""
from __future__ import annotations

import difflib
from pathlib import Path

from glyco_guard.params import param_schema as ps
from glyco_ros.param_table import check
from glyco_guard.params.params_file import NODE_NAMES, ConfigFileError, merge, params_entries
from margin_adaptor_node.monitor import MonitorConfig
from safety_filter_node.filter_config import FilterConfig

__all__ = ["ConfigFileError", "validate"]


def validate(files: list[Path]) -> dict:
    """The merged {node: block} of `files` (in order, as repeated --params-file merge them), or
    ConfigFileError ("<file>: <node>: <key>: what is wrong") for the first problem found."""
    schemas = _schemas()
    merged: dict = {name: {} for name in NODE_NAMES}
    for path in files:
        for key, nodes, block in params_entries(path):
            if len(nodes) > 1:           # a wildcard over several nodes: keys every node takes
                _walk(block, ps.WILDCARD, f"{path}: {key}")
            else:
                node = nodes[0]
                schema = dict(schemas[node])
                if node == "safety_filter":   # one block per named constraint
                    names = block.get("constraints", merged["safety_filter"].get("constraints"))
                    for name in names if isinstance(names, list) else []:
                        if isinstance(name, str) and name not in schema:
                            schema[name] = ps.CONSTRAINT_BLOCK
                _walk(block, schema, f"{path}: {key}")
            for name in nodes:
                merged[name] = merge(merged[name], block)
        for name in NODE_NAMES:
            try:
                _CORE_CHECKS[name](merged[name])
            except ValueError as exc:
                raise ConfigFileError(f"{path}: {_node_message(name, exc)}") from None
    if files:
        _check_timeouts(merged, files[-1])
        _check_monitor_signal(merged, files[-1])
        _check_margins(merged, files[-1])
    return merged


def _check_margins(merged: dict, path: Path) -> None:
    """The adaptor's θ range must lie within the filter's accepted one: a request outside it is
    refused by the filter (counted, never in force), so the learner would explore margins that never
    act. Checked on the merged files (either side may be set by a later file)."""
    sc = merged["scenario"]
    if sc.get("adaptor") is False or sc.get("filter") is False:
        return
    from margin_adaptor_node.adaptor_config import AdaptorConfig
    from safety_filter_node.params import filter_config_from_params
    fdsa = AdaptorConfig.from_dict(_without_extras("margin_adaptor", merged["margin_adaptor"])).fdsa
    cfg = filter_config_from_params(merged["safety_filter"])
    for key, values, ok in (("theta_min", fdsa.theta_min, lambda v: v >= cfg.theta_min),
                            ("theta_max", fdsa.theta_max, lambda v: v <= cfg.theta_max)):
        if not all(ok(float(v)) for v in (values if isinstance(values, (list, tuple)) else [values])):
            raise ConfigFileError(
                f"{path}: margin_adaptor: fdsa.{key} ({_plain(values)}) must lie within safety_filter: "
                f"[theta_min, theta_max] = [{cfg.theta_min}, {cfg.theta_max}]: the filter refuses "
                "every θ outside it")


def _plain(values):
    return list(values) if isinstance(values, tuple) else values


def _check_timeouts(merged: dict, path: Path) -> None:
    """The filter's certified fallback must reach the plant before the plant's own deadline."""
    stale = merged["safety_filter"].get("stale_timeout_s", ps.default("safety_filter", "stale_timeout_s"))
    step = merged["perfusion_sim"].get("step_timeout_s", ps.default("perfusion_sim", "step_timeout_s"))
    if isinstance(stale, (int, float)) and isinstance(step, (int, float)) and not stale < step:
        raise ConfigFileError(f"{path}: safety_filter: stale_timeout_s ({stale}) must be below "
                              f"perfusion_sim: step_timeout_s ({step}), so the filter's certified "
                              "fallback reaches the plant before the plant's own deadline")


def _check_monitor_signal(merged: dict, path: Path) -> None:
    """A monitor that watches the filter's mismatch estimate needs a filter that makes one (else
    every baseline sample is rejected and the adaptor never monitors)."""
    monitor = merged["margin_adaptor"].get("monitor")
    signal = monitor.get("signal", MonitorConfig.signal) if isinstance(monitor, dict) else MonitorConfig.signal
    estimate = merged["safety_filter"].get("disturbance_estimate", FilterConfig.disturbance_estimate)
    if signal == "mismatch" and estimate == "none":
        raise ConfigFileError(f"{path}: margin_adaptor: monitor.signal: 'mismatch' watches the filter's "
                              "mismatch estimate, but safety_filter: disturbance_estimate is 'none' "
                              "(use one_step)")


# ------------------------------------------------------------------------------ key tree and leaves
def _schemas() -> dict[str, dict]:
    """{node: {key: Param | sub-schema}} from the core trees, the vector fields and NODE_EXTRAS."""
    vectors = ps.vector_fields()

    def from_tree(tree: dict, prefix: str = "") -> dict:
        out = {}
        for key, default in tree.items():
            if isinstance(default, dict):
                out[key] = from_tree(default, f"{prefix}{key}.")
            elif f"{prefix}{key}" in vectors:
                out[key] = ps.Param("float_or_list", default)
            else:
                out[key] = ps.Param(_kind(default), default)
        return out

    schemas = {node: from_tree(tree) for node, tree in ps.core_trees().items()}
    for node, extras in ps.NODE_EXTRAS.items():
        schemas[node].update(extras)
    schemas["scenario"]["events"] = [ps.EVENT_KEYS]   # a list of mappings
    schemas["scenario"]["sweep"] = ps.SWEEP_KEYS
    return schemas


def _kind(default) -> str:
    if isinstance(default, bool):
        return "bool"
    if isinstance(default, int):
        return "int"
    if isinstance(default, float):
        return "float"
    if isinstance(default, (list, tuple)):
        return "str_list"
    return "str"


def _unknown(name: str, known, where: str) -> ConfigFileError:
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ConfigFileError(f"{where}: unknown parameter {name!r}{hint}")


def _walk(block, schema: dict, where: str, prefix: str = "") -> None:
    if not isinstance(block, dict):
        raise ConfigFileError(f"{where}: {prefix.rstrip('.')}: must be a mapping of "
                              f"{', '.join(sorted(map(str, schema)))}, got {block!r}")
    for key, value in block.items():
        name = f"{prefix}{key}"
        spec = schema.get(key)
        if spec is None:
            raise _unknown(name, [f"{prefix}{k}" for k in schema], where)
        if isinstance(spec, list):          # list of mappings (scenario.events)
            if not isinstance(value, list):
                raise ConfigFileError(f"{where}: {name}: must be a list of mappings, got {value!r}")
            for i, item in enumerate(value):
                _walk(item, spec[0], where, f"{name}[{i}].")
        elif isinstance(spec, dict):
            _walk(value, spec, where, f"{name}.")
        else:
            _check_leaf(spec, value, name, where)


def _check_leaf(p: ps.Param, value, name: str, where: str) -> None:
    try:
        check(p, value, f"{where}: {name}")
    except ValueError as exc:
        raise ConfigFileError(str(exc)) from None


# ------------------------------------------------------------------------------ the cores' validators
def _node_message(node: str, exc: Exception) -> str:
    """'safety_filter.horizon: ...' -> 'safety_filter: horizon: ...' (one format for every rule)."""
    text = str(exc)
    if node == "safety_filter":  # the core calls the initial margin theta_default
        text = text.replace("theta_default", "theta")
    if text.startswith(node + "."):
        return f"{node}: {text[len(node) + 1:]}"
    if text.startswith(node + ":"):
        return text
    return f"{node}: {text}"


def _without_extras(node: str, block: dict) -> dict:
    extras = ps.NODE_EXTRAS[node]
    return {k: v for k, v in block.items() if k not in extras or extras[k].default is ps.CORE}


def _check_perfusion_sim(b: dict) -> None:
    from perfusion_model.glycosylation import glycosylation_map
    from perfusion_model.reactor import ReactorConfig
    from perfusion_sim.simulator import UncertaintyConfig
    ReactorConfig.from_dict(b.get("reactor"), "perfusion_sim.reactor")
    UncertaintyConfig.from_dict(b.get("uncertainty"), "perfusion_sim.uncertainty")
    glycosylation_map(b.get("glycosylation"))


def _check_controller(b: dict) -> None:
    from controller_node.p_controller import PControllerConfig
    PControllerConfig.from_dict(_without_extras("controller", b), "controller")


def _check_safety_filter(b: dict) -> None:
    from perfusion_model.reactor import ReactorConfig
    from safety_filter_node.params import filter_config_from_params
    filter_config_from_params(b, "safety_filter")
    ReactorConfig.from_dict(b.get("reactor"), "safety_filter.reactor")


def _check_margin_adaptor(b: dict) -> None:
    from margin_adaptor_node.adaptor_config import AdaptorConfig
    AdaptorConfig.from_dict(_without_extras("margin_adaptor", b), "margin_adaptor")


def _check_scenario(b: dict) -> None:
    from glyco_guard.params.scenario_events import Event
    for i, e in enumerate(b.get("events") or []):
        Event.from_dict(e, f"scenario.events[{i}]")


_CORE_CHECKS = {"perfusion_sim": _check_perfusion_sim, "controller": _check_controller,
                "safety_filter": _check_safety_filter, "margin_adaptor": _check_margin_adaptor,
                "audit_recorder": lambda b: None, "scenario": _check_scenario}
