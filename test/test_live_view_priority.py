"""The live view yields the CPU to the graph: sampled it runs SCHED_IDLE (never preempts a node
when a message wakes it), forwarding every message it runs at nice +10 (it must keep up)."""
import subprocess
import sys
from pathlib import Path

import pytest

CODE = ("import os, sys\n"
        "from glyco_guard.live.process import lower_priority\n"
        "before = os.nice(0)\n"
        "got = lower_priority(sampled=sys.argv[1] == 'sampled')\n"
        "print(got, os.sched_getscheduler(0) == os.SCHED_IDLE, os.nice(0) - before)\n")


@pytest.mark.parametrize("mode, expect", [("sampled", ["SCHED_IDLE", "True", "0"]),
                                          ("every", ["nice", "+10", "False", "10"])])
def test_live_view_process_lowers_its_own_priority(mode, expect):
    out = subprocess.run([sys.executable, "-c", CODE, mode], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1], timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == expect
