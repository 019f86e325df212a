"""The validated loader of the ROS-style parameter files for in-process runs and `glyco-guard run`.

The nodes get the very same files through `--ros-args --params-file`, so an in-process experiment and
a ROS 2 run of a scenario are configured by one source. The parsing (node keys as rclpy matches them,
file order, the nested namespace form) is glyco_guard/params/params_file.py; this module adds the
check (config_validation.py) before anything starts, and re-exports the parsing names its importers use.
"""
from __future__ import annotations

from pathlib import Path

from glyco_guard.params.params_file import (  # noqa: F401  (re-exported)
    BASE_CONFIG, CONFIG_DIR, DEFAULT_SCENARIO, NODE_NAMES, ConfigFileError, load_params_file, merge,
    node_key_matches, params_entries, scenario_file)


def load_config(*paths: Path | str, include_base: bool = True, validate: bool = True) -> dict:
    """Merged {node_name: params} for every node, base file first.

    `validate` (default) first checks every key, type and range (config_validation.py), so the
    ROS 2 run and the in-process experiments refuse a typo before anything starts; the check
    returns the blocks it merged, so each file is parsed once."""
    files = ([BASE_CONFIG] if include_base else []) + [Path(p) for p in paths]
    if validate:
        from glyco_guard.params.config_validation import validate as check
        return check(files)
    merged: dict = {name: {} for name in NODE_NAMES}
    for path in files:
        for _key, nodes, params in params_entries(path):
            for name in nodes:
                merged[name] = merge(merged[name], params)
    return merged
