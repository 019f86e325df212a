"""Read the ROS-style YAML parameter files (`node_name: ros__parameters: ...`) for in-process runs.

The nodes get the very same files through `--ros-args --params-file`, so an in-process experiment and
a ROS 2 run of a scenario are configured by one source. Later files override earlier ones key by key,
as repeated `--params-file` arguments do in ROS 2.
"""
from __future__ import annotations

import copy
import sys
from pathlib import Path

import yaml


def _config_dir() -> Path:
    """config/ of the source tree, else the installed share/glyco_guard/config."""
    source = Path(__file__).resolve().parent.parent / "config"
    if source.is_dir():
        return source
    return Path(sys.prefix) / "share" / "glyco_guard" / "config"


CONFIG_DIR = _config_dir()
BASE_CONFIG = CONFIG_DIR / "glyco_guard.yaml"
NODE_NAMES = ("perfusion_sim", "controller", "safety_filter", "margin_adaptor", "audit_recorder",
              "scenario")


class ConfigFileError(ValueError):
    """A parameter file is unreadable or malformed; the message names the file and the key."""


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_params_file(path: Path | str) -> dict:
    """{node_name: params} from one file; `/**` entries are merged into every node's block."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigFileError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        doc = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ConfigFileError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise ConfigFileError(f"{path}: top level must be a mapping of node names")
    out = {}
    for node, block in doc.items():
        if not isinstance(block, dict) or "ros__parameters" not in block:
            raise ConfigFileError(f"{path}: {node}: expected a 'ros__parameters' mapping")
        params = block["ros__parameters"] or {}
        if not isinstance(params, dict):
            raise ConfigFileError(f"{path}: {node}.ros__parameters: must be a mapping")
        name = str(node).removeprefix("/**/").lstrip("/")
        if name not in NODE_NAMES and name != "**":
            raise ConfigFileError(f"{path}: unknown node {node!r}; known: {', '.join(NODE_NAMES)}")
        out[name] = params
    return out


def load_config(*paths: Path | str, include_base: bool = True, validate: bool = True) -> dict:
    """Merged {node_name: params} for every node, base file first.

    `validate` (default) first checks every key, type and range (config_validation.py), so the
    ROS 2 run and the in-process experiments refuse a typo before anything starts."""
    files = ([BASE_CONFIG] if include_base else []) + [Path(p) for p in paths]
    if validate:
        from glyco_guard.config_validation import validate as check
        check(files)
    merged: dict = {name: {} for name in NODE_NAMES}
    for path in files:
        doc = load_params_file(path)
        wildcard = doc.pop("**", {})
        for name in NODE_NAMES:
            merged[name] = _merge(merged[name], wildcard)
        for name, params in doc.items():
            merged[name] = _merge(merged[name], params)
    return merged


def scenario_file(name: str) -> Path:
    """The parameter file of a named scenario in config/ (e.g. 'paper' -> config/paper.yaml)."""
    path = CONFIG_DIR / f"{name.replace('-', '_')}.yaml"
    if not path.is_file():
        known = sorted(p.stem.replace('_', '-') for p in CONFIG_DIR.glob("*.yaml")
                       if p != BASE_CONFIG)
        raise ConfigFileError(f"unknown scenario {name!r} (no {path}); known: {', '.join(known)}")
    return path
