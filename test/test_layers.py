"""The layers hold at run time too: each node's process loads its own package, the ROS plumbing and
the model, and nothing of the other nodes or of glyco_guard (the static contract is .importlinter).

A fresh interpreter imports the node module as glyco_ros.node_launcher does and reports which
first-party packages are in sys.modules.
"""
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIRST_PARTY = ("glyco_guard", "perfusion_sim", "plant_gateway", "safety_filter_node", "margin_adaptor_node",
               "controller_node", "audit_recorder", "glyco_ros", "perfusion_model")
NODES = {   # node module -> the first-party packages its process may load
    "perfusion_sim.node": {"perfusion_sim", "glyco_ros", "perfusion_model"},
    "plant_gateway.node": {"plant_gateway", "glyco_ros", "perfusion_model"},
    "safety_filter_node.node": {"safety_filter_node", "glyco_ros", "perfusion_model"},
    "margin_adaptor_node.node": {"margin_adaptor_node", "glyco_ros", "perfusion_model"},
    "controller_node.node": {"controller_node", "glyco_ros", "perfusion_model"},
    "audit_recorder.node": {"audit_recorder", "glyco_ros", "perfusion_model"},
}


def _code(module: str) -> str:
    return (f"import importlib, json, sys; importlib.import_module({module!r}); "
            f"print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & set({list(FIRST_PARTY)!r}))))")


@pytest.fixture(scope="module")
def loaded():
    """{node module: first-party packages its fresh interpreter loaded}; the interpreters run side by side."""
    procs = {m: subprocess.Popen([sys.executable, "-c", _code(m)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, cwd=REPO) for m in NODES}
    out = {}
    for module, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr
        out[module] = set(json.loads(stdout.strip().splitlines()[-1]))
    return out


@pytest.mark.parametrize("module", sorted(NODES))
def test_a_node_process_loads_only_its_own_package_the_plumbing_and_the_model(loaded, module):
    assert module.split(".")[0] in loaded[module]
    assert loaded[module] <= NODES[module], f"{module} also loads {sorted(loaded[module] - NODES[module])}"


@pytest.mark.parametrize("plant", ["perfusion_sim.node", "plant_gateway.node"])
def test_the_plant_process_loads_no_controller_or_adaptor_module(loaded, plant):
    other_plant = "perfusion_sim" if plant.startswith("plant_gateway") else "plant_gateway"
    assert not loaded[plant] & {"controller_node", "margin_adaptor_node", "safety_filter_node", "glyco_guard",
                                other_plant}


HEAVY = ("rclpy", "casadi", "dask", "distributed", "numpy", "scipy", "matplotlib")


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["experiment", "--help"]])
def test_cli_help_loads_only_what_the_chosen_command_needs(argv):
    """`glyco-guard --help` imports no solver, ROS or Dask (bench/cli_startup.py times it);
    `run --help` imports the supervisor's module, which keeps rclpy and CasADi for run time."""
    code = ("import contextlib, io, json, sys\n"
            "from glyco_guard.cli import build_parser\n"
            f"argv = {argv!r}\n"
            "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
            "    build_parser(argv).parse_args(argv)\n"
            f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert not {"rclpy", "casadi", "dask", "distributed"} & set(loaded), loaded
    if argv == ["--help"]:
        assert loaded == [], loaded
