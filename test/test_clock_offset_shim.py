"""The clock-offset shim (glyco_guard/testkit/clock_offset.c) the multi-host test uses to give host b a
wall clock an hour ahead: it must shift the clock and nothing else. The first version shifted
clock_gettime only, so the absolute realtime deadlines a process computed were an hour late for
its own kernel: a Fast DDS participant under it delivered nothing and was dropped by its peers
after its 20 s lease (the multi-host clock test failed in 2 of 6 fresh-clone runs)."""
import subprocess
import sys
import time

import pytest

from glyco_guard.testkit import netlab
from ros_fixtures import HELPERS, domain, ros_context, start, wait_until

OFFSET_S = 3600.0

TIMED_WAIT = r"""
import ctypes, os, tempfile, time
libc = ctypes.CDLL(None, use_errno=True)
class timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]
def deadline(s, clock=0):                                   # 0 CLOCK_REALTIME (shifted), 1 MONOTONIC
    ts = timespec(); libc.clock_gettime(clock, ctypes.byref(ts))
    ns = ts.tv_sec * 10**9 + ts.tv_nsec + int(s * 1e9)
    return timespec(ns // 10**9, ns % 10**9)
with tempfile.NamedTemporaryFile() as f:                  # the kernel stamps it with the real clock
    out = [time.time() - os.fstat(f.fileno()).st_mtime]
sem = ctypes.create_string_buffer(64); libc.sem_init(sem, 0, 0)
t = time.monotonic(); libc.sem_timedwait(sem, ctypes.byref(deadline(0.2))); out.append(time.monotonic() - t)
mutex = ctypes.create_string_buffer(64); libc.pthread_mutex_init(mutex, None); libc.pthread_mutex_lock(mutex)
cond = ctypes.create_string_buffer(64); libc.pthread_cond_init(cond, None)
t = time.monotonic(); libc.pthread_cond_timedwait(cond, mutex, ctypes.byref(deadline(0.2))); out.append(time.monotonic() - t)
attr = ctypes.create_string_buffer(16); libc.pthread_condattr_init(attr); libc.pthread_condattr_setclock(attr, 1)
mono = ctypes.create_string_buffer(64); libc.pthread_cond_init(mono, attr)   # its deadline is left alone
t = time.monotonic(); libc.pthread_cond_timedwait(mono, mutex, ctypes.byref(deadline(0.2, 1))); out.append(time.monotonic() - t)
t = time.monotonic(); libc.clock_nanosleep(0, 1, ctypes.byref(deadline(0.2)), None); out.append(time.monotonic() - t)
print(*out)
"""


@pytest.fixture(scope="module")
def shim(tmp_path_factory):
    return netlab.clock_offset_library(tmp_path_factory.mktemp("shim"))


def test_shim_shifts_the_wall_clock_and_keeps_absolute_waits_as_long_as_asked(shim):
    env = {"LD_PRELOAD": str(shim), "GG_CLOCK_OFFSET_S": str(OFFSET_S)}
    out = subprocess.run([sys.executable, "-c", TIMED_WAIT], env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    skew, *waits = (float(v) for v in out.stdout.split())
    assert abs(skew - OFFSET_S) < 0.1, skew
    assert len(waits) == 4 and all(0.15 < w < 5.0 for w in waits), waits      # not ~1 h, not 0


@pytest.mark.ros
def test_a_participant_an_hour_ahead_keeps_delivering(shim, tmp_path):
    from std_msgs.msg import Float64
    got = []
    with domain() as did, ros_context(did) as (ctx, executor):
        talker = start([str(HELPERS / "skewed_talker.py")], did, tmp_path, "talker",
                       LD_PRELOAD=str(shim), GG_CLOCK_OFFSET_S=str(OFFSET_S))
        try:
            from rclpy.node import Node
            node = Node("skew_listener", context=ctx)
            node.create_subscription(Float64, "skew_probe", lambda m: got.append((m.data, time.time())), 10)
            executor.add_node(node)
            assert wait_until(lambda: len(got) >= 5, timeout=60, spin=executor), talker.log_text()[-2000:]
            n_first = len(got)
            # past the 20 s participant lease: the talker must still be there and delivering
            t_end = time.monotonic() + 25
            while time.monotonic() < t_end:
                executor.spin_once(timeout_sec=0.1)
            assert node.count_publishers("skew_probe") == 1
            assert len(got) - n_first >= 150, (n_first, len(got))     # 10 Hz for 25 s
            assert all(abs(sent - recv - OFFSET_S) < 1.0 for sent, recv in got)
        finally:
            talker.stop(timeout=10)
