"""The package is a valid ament_python package for ROS users (colcon), not a plain Python fallback."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
COLCON = Path(sys.executable).parent / "colcon"


@pytest.mark.ros
def test_colcon_identifies_and_builds_ament_python(tmp_path):
    colcon = str(COLCON) if COLCON.exists() else shutil.which("colcon")
    assert colcon, "colcon is a test dependency (requirements.txt)"
    listed = subprocess.run([colcon, "--log-base", str(tmp_path / "log"), "list", "--base-paths",
                             str(ROOT)], capture_output=True, text=True, check=True)
    assert "glyco_guard" in listed.stdout and "(ros.ament_python)" in listed.stdout, listed.stdout
    assert "Failed to parse ROS package manifest" not in listed.stderr, listed.stderr
    built = subprocess.run([colcon, "--log-base", str(tmp_path / "log"), "build", "--base-paths",
                            str(ROOT), "--build-base", str(tmp_path / "build"), "--install-base",
                            str(tmp_path / "install")], capture_output=True, text=True, cwd=tmp_path)
    assert built.returncode == 0, built.stdout + built.stderr
    install = tmp_path / "install" / "glyco_guard"
    for exe in ("perfusion_sim", "plant_gateway", "controller", "safety_filter", "margin_adaptor", "audit_recorder",
                "glyco-guard"):
        assert (install / "lib" / "glyco_guard" / exe).exists(), exe   # where `ros2 run` looks
    share = install / "share" / "glyco_guard"
    assert (share / "package.xml").exists()
    assert (share / "config" / "glyco_guard.yaml").exists()
    assert (install / "share" / "ament_index" / "resource_index" / "packages" / "glyco_guard").exists()
