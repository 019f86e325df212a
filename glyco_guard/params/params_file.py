"""Parse the ROS-style YAML parameter files (`node_name: ros__parameters: ...`): no validation here.

Why apart from the loader (glyco_guard/params/config.py): the validator needs this parsing and the loader
needs the validator; with the parsing in its own module neither imports the other, and each file is
parsed once (the validator returns the merged blocks it checked).

The nodes get the very same files through `--ros-args --params-file`, so an in-process experiment and
a ROS 2 run of a scenario are configured by one source. Later files override earlier ones key by key,
as repeated `--params-file` arguments do in ROS 2.

Node keys follow rclpy (Node.get_parameters: a key gets a leading '/', then '/*' -> '(/\\w+)', so
'/**' -> '(/\\w+)*', and must match the node's fully qualified name exactly): `/perfusion/safety_filter`,
`/**`, `/**/safety_filter`, `/perfusion/*`, `/*/safety_filter`, and the nested namespace form
(`/perfusion: {safety_filter: {ros__parameters: ...}}`) as the rcl YAML parser reads it. The run's
nodes are `/perfusion/<name>` (`scenario` counts as `/perfusion/scenario`). One glyco_guard
convention on top: a plain single name (`safety_filter:`) means that node wherever the run puts it
(rclpy would read it as `/safety_filter`); glyco-guard writes the nodes' own file with `/**/<name>`
keys. Within a file the entries apply in file order (a later entry wins, as in rclpy); a key that
matches none of the run's nodes, and a file without entries, are errors naming the file.
"""
from __future__ import annotations

import copy
import re
import sys
from pathlib import Path

import yaml

from glyco_guard.proc.graph_names import NAMESPACE, NODES


def _config_dir() -> Path:
    """config/ of the source tree, else the installed share/glyco_guard/config."""
    source = Path(__file__).resolve().parents[2] / "config"
    if source.is_dir():
        return source
    return Path(sys.prefix) / "share" / "glyco_guard" / "config"


CONFIG_DIR = _config_dir()
BASE_CONFIG = CONFIG_DIR / "glyco_guard.yaml"
# the scenario of `glyco-guard run`, `glyco-guard serve` and `ros2 launch` when none is named: the
# short check (the case study is `--scenario paper`, as the main job names it)
DEFAULT_SCENARIO = "smoke"
# the blocks of a params file: the graph's nodes and `scenario` (read by glyco-guard alone)
NODE_NAMES = (*NODES, "scenario")


class ConfigFileError(ValueError):
    """A parameter file is unreadable or malformed; the message names the file and the key."""


def merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def node_key_matches(key: str, names=NODE_NAMES, namespace: str = NAMESPACE) -> tuple[str, ...]:
    """The nodes of `names` a params-file node key applies to (rclpy's rule, see the module doc)."""
    key = str(key)
    if "/" not in key and key != "**" and "*" not in key:
        return (key,) if key in names else ()       # our convention: the node, wherever it runs
    fq = key if key.startswith("/") else "/" + key
    try:
        rule = re.compile(fq.replace("/*", r"(/\w+)"))
    except re.error:
        return ()
    return tuple(n for n in names if rule.fullmatch(f"{namespace}/{n}"))


def params_entries(path: Path | str) -> list[tuple[str, tuple[str, ...], dict]]:
    """[(node key as written, the nodes it applies to, its ros__parameters)] in file order."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigFileError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigFileError(f"{path}: not valid YAML: {exc}") from None
    if doc is None or doc == {}:
        raise ConfigFileError(f"{path}: empty parameter file (no node entries): give at least one "
                              "'<node>: ros__parameters: ...' entry, or leave the file out")
    if not isinstance(doc, dict):
        raise ConfigFileError(f"{path}: top level must be a mapping of node names")
    out: list = []

    def walk(mapping: dict, prefix: str) -> None:
        for node, block in mapping.items():
            key = f"{prefix}/{node}" if prefix else str(node)
            if isinstance(block, dict) and "ros__parameters" not in block and block and \
                    all(isinstance(v, dict) for v in block.values()):
                walk(block, key.rstrip("/"))           # a namespace level (the nested form)
                continue
            if not isinstance(block, dict) or "ros__parameters" not in block:
                raise ConfigFileError(f"{path}: {key}: expected a 'ros__parameters' mapping")
            params = block["ros__parameters"] or {}
            if not isinstance(params, dict):
                raise ConfigFileError(f"{path}: {key}.ros__parameters: must be a mapping")
            matched = node_key_matches(key)
            if not matched:
                raise ConfigFileError(
                    f"{path}: unknown node {key!r}: it matches none of the run's nodes "
                    f"({', '.join(f'{NAMESPACE}/{n}' for n in NODE_NAMES)}); write '<name>:', "
                    f"'{NAMESPACE}/<name>:', '/**/<name>:' or '/**:'")
            out.append((key, matched, params))
    walk(doc, "")
    return out


def load_params_file(path: Path | str) -> dict:
    """{node_name: params} from one file, every entry applied to the nodes it matches, in file
    order; an entry that matches every node is also kept under '**'."""
    out: dict = {}
    for _key, nodes, params in params_entries(path):
        if len(nodes) == len(NODE_NAMES):
            out["**"] = merge(out.get("**", {}), params)
        for name in nodes:
            out[name] = merge(out.get(name, {}), params)
    return out


def scenario_file(name: str) -> Path:
    """The parameter file of a named scenario in config/ (e.g. 'paper' -> config/paper.yaml)."""
    path = CONFIG_DIR / f"{name.replace('-', '_')}.yaml"
    if not path.is_file():
        known = sorted(p.stem.replace('_', '-') for p in CONFIG_DIR.glob("*.yaml")
                       if p != BASE_CONFIG)
        raise ConfigFileError(f"unknown scenario {name!r} (no {path}); known: {', '.join(known)}")
    return path
