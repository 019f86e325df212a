"""glyco_guard.proc.supervision: escalation, exit codes, peak RSS."""
import sys

from glyco_guard.proc.supervision import Child, ros_env
from ros_fixtures import wait_until
import pytest

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)

READY = "import sys, signal, time; {setup}; print('ready', flush=True); time.sleep(120)"


def child(tmp_path, setup, name="child"):
    return Child([sys.executable, "-c", READY.format(setup=setup)], env=ros_env(0),
                 log_path=tmp_path / f"{name}.log")


def test_sigint_is_enough_for_a_well_behaved_child(tmp_path):
    c = child(tmp_path, "signal.signal(signal.SIGINT, lambda *a: sys.exit(0))")
    assert wait_until(lambda: "ready" in c.log_text(), 30)
    result = c.stop(timeout=10)
    assert (result.returncode, result.signal) == (0, "SIGINT")


def test_escalates_to_sigterm_then_sigkill(tmp_path):
    c = child(tmp_path, "signal.signal(signal.SIGINT, signal.SIG_IGN)")
    assert wait_until(lambda: "ready" in c.log_text(), 30)
    assert c.stop(timeout=1).signal == "SIGTERM"
    c = child(tmp_path, "signal.signal(signal.SIGINT, signal.SIG_IGN); "
                        "signal.signal(signal.SIGTERM, signal.SIG_IGN)", name="stubborn")
    assert wait_until(lambda: "ready" in c.log_text(), 30)
    result = c.stop(timeout=1)
    assert (result.returncode, result.signal) == (-9, "SIGKILL")


def test_peak_rss_and_env(tmp_path):
    c = child(tmp_path, "import os; block = bytearray(64 * 2**20); "
                        "print(os.environ['ROS_DOMAIN_ID'], os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'])")
    try:
        assert wait_until(lambda: "ready" in c.log_text(), 30)
        assert c.peak_rss_kib() > 64 * 1024
    finally:
        result = c.stop(timeout=1)
    assert result.peak_rss_kib > 64 * 1024
    assert "0 LOCALHOST" in c.log_text()


def test_cpu_seconds_of_a_busy_child_are_reported(tmp_path):
    """The CPU a child burned (user + system, sampled at every poll) reaches its StopResult; an
    idle child's stays near zero. summary.json's `nodes.<name>.cpu_s` is this figure."""
    busy = child(tmp_path, "t = time.process_time(); exec('while time.process_time() - t < 0.6: pass')",
                 name="busy")
    idle = child(tmp_path, "pass", name="idle")
    try:
        assert wait_until(lambda: "ready" in busy.log_text() and "ready" in idle.log_text(), 60)
        busy.poll(), idle.poll()
    finally:
        b, i = busy.stop(timeout=5), idle.stop(timeout=5)
    assert 0.6 <= b.cpu_s < 5.0 and busy.cpu_s == b.cpu_s
    assert i.cpu_s is not None and i.cpu_s < b.cpu_s - 0.4
