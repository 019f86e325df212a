"""glyco_guard.run.loop_cpu: start-up CPU apart from the steady loop's, per process, from /proc."""
import os
import subprocess
import sys
import time

import pytest

from glyco_guard.run import loop_cpu


@pytest.mark.parametrize("samples, first", [(60, 30), (300, 50), (600, 60), (6000, 600), (4, 2)])
def test_the_window_starts_after_the_warm_up(samples, first):
    assert loop_cpu.warmup_samples(samples) == first


def _burn(seconds: float) -> None:
    t_end = time.process_time() + seconds
    while time.process_time() < t_end:
        pass


def test_steady_cpu_per_sample_per_process_leaves_start_up_out():
    """A child that burns CPU only before the first sample (its start-up) and one that burns it
    in the window: the start-up is counted as start-up only; the window is the busy one's."""
    busy_late = subprocess.Popen([sys.executable, "-c", "import sys,time; sys.stdin.readline()\n"
                                  "t=time.process_time()+0.3\nwhile time.process_time()<t: pass\n"
                                  "sys.stdin.readline()"], stdin=subprocess.PIPE, text=True)
    idle = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.readline()"],
                            stdin=subprocess.PIPE, text=True)
    try:
        cpu = loop_cpu.LoopCpu(100, lambda: {"busy": busy_late.pid, "idle": idle.pid})
        _burn(0.2)                               # the supervisor's own start-up
        cpu.at_sample(-1)                        # no sample yet: no mark
        assert cpu.marks == {}
        cpu.at_sample(0)
        cpu.at_sample(50)
        busy_late.stdin.write("\n")
        busy_late.stdin.flush()
        deadline = time.monotonic() + 30
        while (loop_cpu.cpu_s(busy_late.pid) or 0) - cpu.marks["warm"][1]["busy"][1] < 0.25:
            assert time.monotonic() < deadline, "the child never got its CPU"
            time.sleep(0.05)
        cpu.at_sample(100, end=True)
        s = cpu.summary()
    finally:
        for p in (busy_late, idle):
            p.kill()
            p.wait()
    assert s["cpu_startup_s"]["supervisor"] >= 0.2
    assert s["cpu_steady_window"]["from_sample"] == 50 and s["cpu_steady_window"]["to_sample"] == 100
    per = s["cpu_steady_ms_per_sample"]
    assert per["busy"] >= 0.25 * 1e3 / 50 - 0.5 and per["idle"] < 0.5, per
    assert per["supervisor"] < per["busy"], per     # its start-up burn is not in the window
    assert s["cpu_steady_ms_per_sample_total"] == pytest.approx(sum(per.values()), abs=0.02)
    assert set(s["rss_mb_at_window_end"]) == {"busy", "idle", "supervisor"}
    assert s["rss_mb_at_window_end"]["supervisor"] > 10


def test_a_process_respawned_inside_the_window_has_no_figure():
    pids = {"node": os.getpid()}
    cpu = loop_cpu.LoopCpu(100, lambda: dict(pids))
    cpu.at_sample(50)
    pids["node"] = os.getppid()                 # a new process under the same name (both readable)
    cpu.at_sample(100, end=True)
    assert cpu.summary()["cpu_steady_ms_per_sample"]["node"] is None


def test_a_resumed_run_warms_up_from_its_first_sample():
    assert loop_cpu.LoopCpu(1000, lambda: {}, first_sample=400).warm_k == 400 + 60


def test_a_run_cut_short_before_the_warm_up_has_no_window():
    cpu = loop_cpu.LoopCpu(600, lambda: {})
    cpu.at_sample(0)
    cpu.at_sample(20, end=True)
    s = cpu.summary()
    assert s["cpu_steady_ms_per_sample"] is None and s["cpu_startup_s"]["supervisor"] > 0
