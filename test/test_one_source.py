"""One source per default, name and QoS: every entry point reads the same value (issue #26).

Entry points: the ROS node (its parameters declared by the node's own `declare_parameters` on an
in-process rclpy node given the params file `glyco-guard run` writes for it: no process started),
the in-process loop (`scenario_loop.build_loop` -> `closed_loop.ClosedLoop`), the launch file (read
with `ast`: no ROS launch install needed) and the CLI (the argparse defaults of `glyco-guard run`
and `serve`).
"""
from __future__ import annotations

import argparse
import ast
import importlib
import io
import json
import tokenize
from pathlib import Path

import pytest
import yaml

from glyco_guard.params.config import (BASE_CONFIG, DEFAULT_SCENARIO, NODE_NAMES, ConfigFileError, load_config,
                                scenario_file)

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch" / "glyco_guard_launch.py"


# ------------------------------------------------------------------------------------ helpers
def node_file(cfg: dict, tmp_path: Path) -> Path:
    """The nodes' params file as `glyco-guard run` (and the launch file) writes it."""
    from glyco_guard.run.plan import node_params
    args = argparse.Namespace(mode="lockstep", seed=None, samples=None, time_scale=1.0)
    gen = node_params(cfg, args, tmp_path)
    path = tmp_path / "nodes.yaml"
    path.write_text(yaml.safe_dump(json.loads(json.dumps(gen["file"])), sort_keys=False))   # as run_graph
    return path


def declared(node_name: str, declare, params_file: Path | None):
    """What a node's `declare_parameters` yields on an rclpy node named as in a run (in this
    process, no DDS peer needed), given `params_file` as `--params-file` (None: `ros2 run` bare)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node

    from ros_fixtures import domain
    args = ["--ros-args"] + (["--params-file", str(params_file)] if params_file else [])
    with domain() as did:
        ctx = Context()
        rclpy.init(args=args, context=ctx, domain_id=did)
        try:
            node = Node(node_name, namespace="perfusion", context=ctx, start_parameter_services=False,
                        enable_rosout=False)
            try:
                return declare(node), {n: p.value for n, p in node.get_parameters_by_prefix("").items()}
            finally:
                node.destroy_node()
        finally:
            rclpy.shutdown(context=ctx)


def in_process(cfg: dict):
    from glyco_guard.experiments.scenario_loop import build_loop
    return build_loop(cfg, 1, use_adaptor=False, compile_plant=False,
                      filter_overrides={"compile_kernels": False})


def launch_default(argument: str):
    """The launch file's DeclareLaunchArgument default of `argument`: a literal, or a name it
    imports (resolved by importing that module, which needs no ROS launch install)."""
    tree = ast.parse(LAUNCH.read_text())
    imported = {a.asname or a.name: node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
                for a in node.names}
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, "id", None) == "DeclareLaunchArgument" \
                and ast.literal_eval(call.args[0]) == argument:
            value = next(k.value for k in call.keywords if k.arg == "default_value")
            if isinstance(value, ast.Name):
                return getattr(importlib.import_module(imported[value.id]), value.id)
            if isinstance(value, ast.Attribute) and isinstance(value.value, ast.Name):   # MODE.default
                owner = getattr(importlib.import_module(imported[value.value.id]), value.value.id)
                return getattr(owner, value.attr)
            return ast.literal_eval(value)
    raise AssertionError(f"{LAUNCH}: no DeclareLaunchArgument({argument!r})")


def cli_defaults(command: str) -> argparse.Namespace:
    from glyco_guard.cli import build_parser
    return build_parser([command]).parse_args([command])


# ------------------------------------------------------------------------------------ theta
def test_theta_starts_at_theta_min_without_a_theta_in_every_entry_point(tmp_path):
    """A file with a theta range but no theta: the node and the in-process loop both start at
    theta_min (the node did; the loop started at 0.0, which this range refuses)."""
    from safety_filter_node.node import declare_parameters
    base = tmp_path / "base.yaml"         # the shipped base without its `theta: 0.0` line
    lines = BASE_CONFIG.read_text().splitlines(keepends=True)
    base.write_text("".join(line for line in lines if not line.strip().startswith("theta:")))
    path = tmp_path / "range.yaml"
    path.write_text("safety_filter:\n  ros__parameters:\n    theta_min: 0.02\n    theta_max: 0.2\n"
                    "margin_adaptor:\n  ros__parameters:\n"
                    "    fdsa: {theta0: 0.02, theta_min: 0.02, theta_max: 0.2}\n")
    cfg = load_config(base, path, include_base=False)
    assert "theta" not in cfg["safety_filter"]
    fcfg, values = declared("safety_filter", declare_parameters, node_file(cfg, tmp_path))
    loop = in_process(cfg)
    assert values["theta"] == fcfg.theta_default == 0.02
    assert loop.theta == float(loop.filter.theta[0]) == 0.02
    # a bare `ros2 run` (no file) and the shipped files: the same start, 0.0 = theta_min
    fcfg_bare, bare = declared("safety_filter", declare_parameters, None)
    shipped = load_config(scenario_file("paper"))
    assert bare["theta"] == fcfg_bare.theta_min == shipped["safety_filter"]["theta"] == in_process(shipped).theta


def test_theta_given_by_the_scenario_reaches_the_node_and_the_loop(tmp_path):
    from safety_filter_node.node import declare_parameters
    path = tmp_path / "fixed.yaml"
    path.write_text("scenario:\n  ros__parameters:\n    theta: 0.05\n    adaptor: false\n")
    cfg = load_config(path)
    _, values = declared("safety_filter", declare_parameters, node_file(cfg, tmp_path))
    assert values["theta"] == in_process(cfg).theta == 0.05


# ------------------------------------------------------------------------------------ exploration
def test_controller_exploration_is_the_papers_everywhere(tmp_path):
    """`ros2 run` (no file), the node in `glyco-guard run`, the in-process loop, the dataclass and
    the YAML: e = 0.05 (the dataclass said 0.0, so a bare node did not explore)."""
    from controller_node.node import declare_parameters
    from controller_node.p_controller import PControllerConfig
    cfg = load_config(scenario_file("paper"))
    bare, _ = declared("controller", declare_parameters, None)
    run, _ = declared("controller", declare_parameters, node_file(cfg, tmp_path))
    values = {"dataclass": PControllerConfig().exploration, "yaml": cfg["controller"]["exploration"],
              "ros2 run": bare.exploration, "glyco-guard run node": run.exploration,
              "in-process": in_process(cfg).controller.config.exploration}
    assert set(values.values()) == {0.05}, values


# ------------------------------------------------------------------------------------ scenario
def test_default_scenario_is_one_for_run_serve_and_launch():
    values = {"run": cli_defaults("run").scenario, "serve": cli_defaults("serve").scenario,
              "launch": launch_default("scenario")}
    assert set(values.values()) == {DEFAULT_SCENARIO}, values
    scenario_file(DEFAULT_SCENARIO)       # it exists


def test_default_mode_and_namespace_are_one_for_run_serve_launch_and_the_nodes():
    from glyco_guard.proc.graph_names import NAMESPACE
    from glyco_ros.param_table import MODE
    from perfusion_sim.params import NODE_PARAMS as PLANT
    from safety_filter_node.params import NODE_PARAMS as FILTER
    modes = {"run": cli_defaults("run").mode, "serve": cli_defaults("serve").mode,
             "launch": launch_default("mode"), "plant node": PLANT["mode"].default,
             "filter node": FILTER["mode"].default}
    assert set(modes.values()) == {MODE.default} == {"lockstep"}, modes
    assert "/" + launch_default("namespace") == NAMESPACE


def test_launch_gives_the_nodes_the_runs_parameters():
    """The launch file writes its nodes' file with run_graph.node_params from load_config, as
    `glyco-guard run` does, so every default above reaches a launched node unchanged."""
    tree = ast.parse(LAUNCH.read_text())
    calls = {getattr(n.func, "id", None) for n in ast.walk(tree) if isinstance(n, ast.Call)}
    assert {"node_params", "load_config", "scenario_file"} <= calls


# ------------------------------------------------------------------------------------ theta ranges
def test_adaptor_range_outside_the_filters_is_refused_naming_file_and_field(tmp_path):
    path = tmp_path / "wide.yaml"
    path.write_text("margin_adaptor:\n  ros__parameters:\n    fdsa: {theta_max: 0.3}\n")
    with pytest.raises(ConfigFileError, match=rf"^{path}: margin_adaptor: fdsa.theta_max \(0.3\) must lie "
                                              r"within safety_filter: \[theta_min, theta_max\] = \[0.0, 0.2\]"):
        load_config(path)
    low = tmp_path / "low.yaml"
    low.write_text("safety_filter:\n  ros__parameters:\n    theta_min: 0.01\n    theta: 0.01\n")
    with pytest.raises(ConfigFileError, match=rf"^{low}: margin_adaptor: fdsa.theta_min \(0.0\)"):
        load_config(low)
    fine = tmp_path / "fine.yaml"          # both ranges moved together; a scenario without adaptor
    fine.write_text("safety_filter:\n  ros__parameters:\n    theta_max: 0.1\n"
                    "margin_adaptor:\n  ros__parameters:\n    fdsa: {theta_max: [0.1, 0.05], theta0: [0.0, 0.0]}\n")
    load_config(fine)
    off = tmp_path / "off.yaml"
    off.write_text("margin_adaptor:\n  ros__parameters:\n    fdsa: {theta_max: 0.3}\n"
                   "scenario:\n  ros__parameters:\n    adaptor: false\n")
    load_config(off)


# ------------------------------------------------------------------------------------ operating point
def test_operating_point_is_read_from_one_place():
    from controller_node.p_controller import PControllerConfig
    from glyco_guard.live.layout import build
    from margin_adaptor_node.violation_cost import CostConfig
    from perfusion_model.operating_point import P_G0_OPT, Q_GLC_REF, U_NOMINAL
    from perfusion_sim.params import NODE_PARAMS as PLANT
    from safety_filter_node.filter_config import DEFAULT_CONSTRAINTS
    cfg = load_config()
    assert cfg["perfusion_sim"]["u_initial"] == PLANT["u_initial"].default == U_NOMINAL
    assert cfg["controller"]["u0"] == PControllerConfig().u0 == U_NOMINAL
    assert cfg["controller"]["p_g0_opt"] == cfg["margin_adaptor"]["cost"]["p_g0_opt"] == P_G0_OPT
    assert cfg["perfusion_sim"]["glycosylation"]["q_ref"] == cfg["margin_adaptor"]["cost"]["q_glc_ref"] \
        == cfg["safety_filter"]["q_glc_max"]["bound"] == DEFAULT_CONSTRAINTS[0].bound == Q_GLC_REF
    assert cfg["perfusion_sim"]["glycosylation"]["p_ref"] == CostConfig().p_g0_opt == P_G0_OPT
    titles = {p.get("title") for p in _panels(build())}
    assert f"q_glc vs its bound ({Q_GLC_REF:g})" in titles and f"P_G0 % vs target ({P_G0_OPT:g} %)" in titles


def _panels(layout):
    if isinstance(layout, dict):
        yield layout
        for v in layout.values():
            yield from _panels(v)
    elif isinstance(layout, list):
        for v in layout:
            yield from _panels(v)


def test_no_operating_point_literal_in_the_code():
    """1.67 and 0.857 are written once (perfusion_model/operating_point.py): as a number token
    anywhere else in the packages, they would drift from it."""
    found = []
    for pkg in ("glyco_guard", "perfusion_sim", "safety_filter_node", "margin_adaptor_node",
                "controller_node", "audit_recorder", "glyco_ros", "perfusion_model", "launch"):
        for path in (REPO / pkg).rglob("*.py"):
            if path.name == "operating_point.py":
                continue
            for tok in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
                if tok.type == tokenize.NUMBER and tok.string in ("1.67", "0.857"):
                    found.append(f"{path.relative_to(REPO)}:{tok.start[0]}: {tok.string}")
    assert not found, found


# ------------------------------------------------------------------------------------ node names
def test_one_list_of_node_names():
    from glyco_guard.proc import graph_names
    from glyco_guard.run import multihost
    from glyco_ros import graph_topics
    setup = (REPO / "setup.py").read_text()
    scripts = {line.split("=")[0].strip().strip('"') for line in setup.splitlines()
               if ".node:main" in line} - {"plant_gateway"}   # the plant's stand-in, not a graph node
    assert graph_names.NODES is graph_topics.NODES is multihost.ALL_NODES
    assert set(graph_names.MODULES) == set(graph_names.NODES) == scripts   # the launch runs these
    assert NODE_NAMES == (*graph_names.NODES, "scenario")
    assert set(graph_topics.WRITERS.values()) <= {*graph_topics.NODES, graph_topics.SUPERVISOR}
    launch = ast.parse(LAUNCH.read_text())
    assert "NODES" in {n.id for n in ast.walk(launch) if isinstance(n, ast.Name)}
    assert not [s.value for s in ast.walk(launch) if isinstance(s, ast.Constant) and s.value in scripts
                and s.value != "margin_adaptor"], "the launch file lists node names of its own"


# ------------------------------------------------------------------------------------ QoS
NODE_FILES = ["perfusion_sim/node.py", "controller_node/node.py", "safety_filter_node/node.py",
              "margin_adaptor_node/node.py", "glyco_guard/run/supervisor_node.py", "glyco_guard/testkit/faults.py"]


def test_qos_comes_from_the_one_table():
    """No node builds a QoS profile or passes a bare depth: each takes glyco_ros/qos.py's."""
    for rel in NODE_FILES:
        tree = ast.parse((REPO / rel).read_text())
        for call in ast.walk(tree):
            name = getattr(call.func, "id", None) or getattr(call.func, "attr", None) \
                if isinstance(call, ast.Call) else None
            assert name != "QoSProfile", f"{rel}:{call.lineno}: a QoSProfile of its own"
            if name in ("create_publisher", "create_subscription", "PinnedSubscription"):
                profile = call.args[3] if name == "PinnedSubscription" or name == "create_subscription" \
                    else call.args[2]
                assert isinstance(profile, ast.Call) and getattr(profile.func, "value", None) is not None \
                    and profile.func.value.id == "qos", f"{rel}:{call.lineno}: QoS not from glyco_ros.qos"


def test_qos_depths_keep_what_every_user_needs():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from glyco_ros import graph_topics, qos
    for topic in graph_topics.NAMESPACED:
        w, r, m = qos.writer(topic), qos.reader(topic), qos.monitor(topic)
        assert w.reliability == r.reliability == m.reliability == ReliabilityPolicy.RELIABLE
        assert w.durability == r.durability == m.durability      # a reader matches its writer
        assert r.depth >= w.depth and m.depth == 1000           # the supervisor misses no sample
    for topic in ("measurement", "q_glc", "p_g0", "safety_filter/status", "margin_adaptor/status"):
        assert qos.writer(topic).durability == DurabilityPolicy.TRANSIENT_LOCAL   # late joiners
    assert qos.writer("measurement").depth == 1 and qos.reader("measurement").depth == 50   # floods
    assert qos.reader("u_applied").depth == qos.reader("scenario/tick").depth == 50
    with pytest.raises(KeyError, match="no QoS for topic 'nope'"):
        qos.writer("nope")


def test_base_config_names_every_node():
    assert set(yaml.safe_load(BASE_CONFIG.read_text())) - {"/**"} == set(NODE_NAMES)


# ------------------------------------------------------------------------------------ one range per value
def _core_entries():
    from controller_node.params import NODE_PARAMS as CONTROLLER
    from perfusion_sim.params import NODE_PARAMS as PLANT
    from glyco_ros.param_table import CORE
    return [(node, name, p) for node, table in (("controller", CONTROLLER), ("perfusion_sim", PLANT))
            for name, p in table.items() if p.default is CORE and p.hi is not None]


def _build_core(node: str, name: str, value):
    if node == "controller":
        from controller_node.p_controller import PControllerConfig
        return PControllerConfig.from_dict({name: value})
    from glyco_ros.input_gate import FallbackPolicy
    return FallbackPolicy(**{{"missed_step_policy": "policy"}.get(name, name): value})


@pytest.mark.parametrize("node,name,p", _core_entries(), ids=lambda v: v if isinstance(v, str) else "")
def test_a_core_field_and_the_config_check_refuse_the_same_values(tmp_path, node, name, p):
    """A field the node's table covers has its range once: the core built from a dict (the
    in-process loop) and the params-file check refuse the same value with the same bounds."""
    too_big = p.hi + (1 if p.kind == "int" else 0.5)
    path = tmp_path / "over.yaml"
    path.write_text(f"{node}:\n  ros__parameters:\n    {name}: {too_big!r}\n")
    bounds = rf"must be in \[{p.lo}, {p.hi}\], got {too_big}"
    with pytest.raises(ConfigFileError, match=bounds):
        load_config(path)
    with pytest.raises(ValueError, match=bounds):
        _build_core(node, name, too_big)
    _build_core(node, name, p.hi)          # the bound itself is accepted by both
    path.write_text(f"{node}:\n  ros__parameters:\n    {name}: {p.hi!r}\n")
    load_config(path)


def test_an_event_and_the_config_check_refuse_the_same_values(tmp_path):
    from glyco_guard.params.scenario_events import Event
    path = tmp_path / "ev.yaml"
    path.write_text("scenario:\n  ros__parameters:\n    events:\n"
                    "      - {parameter: disturbance_scale, value: -0.5, at_sample: 3}\n")
    with pytest.raises(ConfigFileError, match=r"events\[0\].value: must be >= 0.0, got -0.5"):
        load_config(path)
    with pytest.raises(ValueError, match=r"events\[0\].value: must be >= 0.0, got -0.5"):
        Event.from_dict({"parameter": "disturbance_scale", "value": -0.5, "at_sample": 3}, "scenario.events[0]")
