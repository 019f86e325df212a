"""The one exit-code mapping (glyco_ros/exit_codes.py) as `run` and `serve` use it, and the
--controller-node name rules (glyco_guard/run/controller_naming.py); no ROS graph is started."""
from __future__ import annotations

import subprocess
import sys

import pytest

from glyco_guard.run import controller_naming
from glyco_ros.exit_codes import EXIT_USAGE, epilog, exit_for_signal, exit_for_status
from ros_fixtures import REPO


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "glyco_guard.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_the_mapping():
    assert (exit_for_status("ok"), exit_for_status("degraded"), exit_for_status("failed")) == (0, 1, 2)
    assert (exit_for_signal("SIGINT"), exit_for_signal("SIGTERM")) == (130, 143)
    assert EXIT_USAGE == 64


@pytest.mark.parametrize("command", ["run", "serve"])
def test_help_lists_the_exit_codes(command):
    r = cli(command, "--help")
    assert r.returncode == 0 and epilog() in r.stdout, r.stdout[-800:]


@pytest.mark.parametrize("argv, needle", [
    (["run", "--out", "{tmp}/a", "--bogus"], "unrecognized arguments: --bogus"),
    (["run", "--out", "{tmp}/b", "--mode", "fast"], "invalid choice: 'fast'"),
    (["run", "--out", "{tmp}/c", "--controller-node", "9bad"], "--controller-node '9bad': not a ROS node name"),
    (["run", "--out", "{tmp}/d", "--controller-cmd", "python x.py", "--nodes", "perfusion_sim,safety_filter"],
     "keep controller in --nodes"),
    (["serve", "--nodes", "safety_filter", "--domain", "7", "--controller-node", "a//b"],
     "not a ROS node name"),
])
def test_bad_usage_exits_64_naming_the_argument(tmp_path, argv, needle):
    r = cli(*[a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert r.returncode == EXIT_USAGE and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not any(tmp_path.iterdir())          # nothing started, nothing written


def test_controller_names():
    ns = "/perfusion"
    assert controller_naming.trusted_fqn("my_pi", ns) == "/perfusion/my_pi"
    assert controller_naming.trusted_fqn("/plant2/ctl", ns) == "/plant2/ctl"
    assert controller_naming.trusted_fqn("", ns) is None and controller_naming.trusted_fqn(" ", ns) is None
    assert controller_naming.child_remaps("/plant2/ctl") == ["-r", "__node:=ctl", "-r", "__ns:=/plant2"]
    assert controller_naming.child_remaps("/ctl") == ["-r", "__node:=ctl", "-r", "__ns:=/"]
    assert controller_naming.child_remaps(None) == []
    for bad in ("9x", "a-b", "/perfusion/", "a b"):
        with pytest.raises(controller_naming.ControllerNameError, match="not a ROS node name"):
            controller_naming.trusted_fqn(bad, ns)
