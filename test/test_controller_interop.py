"""Any ROS controller, as it comes (issue #25): the examples/ controllers drive the real graph.

Each case is a `glyco-guard run` over real DDS, every node its own process, with the controller a
user copies from examples/ (glyco_guard/testkit/controller_interop.py: the cases, `followed` from the
filter's record against the controller's own log, and the issue's acceptance as `problems()`).
CI runs one of each kind (`CI_CASES`, 60 samples each); `python bench/controller_interop.py` runs
all of them.
"""
import math
import os
import shlex
import subprocess
import sys
import time

import pytest

from glyco_guard.testkit.controller_interop import (CASES, CI_CASES, Case, follow_record, measure,
                                            problems, recovery_samples, run_case)
from glyco_guard.proc.supervision import Child
from ros_fixtures import REPO

SAMPLES = 60


def readme_lines(example: str) -> list[str]:
    """The README's `glyco-guard run` lines that start `example` (a user copies them as they are)."""
    text = (REPO / "README.md").read_text()
    return [line.split(" #")[0].strip() for line in text.splitlines()
            if line.startswith(".venv/bin/glyco-guard run") and f"examples/{example}" in line]


@pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)
@pytest.mark.parametrize("example", ["event_pi_controller.py", "periodic_pi_controller.py"])
def test_the_readme_controller_line_works_as_written(tmp_path, example):
    """The line as written, from the repository (its `.venv/bin/python` is this venv's), only
    --out moved into the test's folder and the run cut to 60 samples."""
    lines = readme_lines(example)
    assert len(lines) == 1, f"README: one `glyco-guard run` line with examples/{example}: {lines}"
    argv = shlex.split(lines[0])
    argv[argv.index("--out") + 1] = str(tmp_path / "run")
    argv = [sys.executable, "-m", "glyco_guard.cli"] + argv[1:] + ["--samples", str(SAMPLES)]
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.pop("ROS_DOMAIN_ID", None)
    t0 = time.monotonic()
    run = Child(argv, env=env, log_path=tmp_path / "run.log", cwd=REPO)
    try:
        code = run.wait(300)
    except subprocess.TimeoutExpired:
        code = None
    finally:
        run.stop(timeout=20)
    kind = "event" if example.startswith("event") else "periodic"
    settle = float(argv[argv.index("--answer-settle") + 1]) if "--answer-settle" in argv else 0.0
    case = Case(f"readme_{kind}", kind, settle_s=settle)
    r = measure(case, tmp_path / "run", SAMPLES, code, time.monotonic() - t0,
                sorted((tmp_path / "run" / "logs").glob("controller*.log")))
    found = problems(case, r)
    assert not found, (found, r, run.log_text()[-2000:])


@pytest.mark.ros
@pytest.mark.parametrize("name", CI_CASES)
def test_a_user_controller_drives_the_plant_and_the_run_says_what_it_saw(tmp_path, name):
    case = CASES[name]
    r = run_case(case, tmp_path / name, samples=SAMPLES)
    found = problems(case, r)
    assert not found, (found, r)
    if case.start != "ours":
        assert r["answers_logged"] >= SAMPLES - 1, r      # the controller really answered
    if case.controller_type == "JointState":                # stamped: paired exactly
        assert r["followed"] == 1.0 and r["stale_answers"] == 0, r
    if case.crash_at is not None:
        assert r["restarts"] == {"controller": 1} or r["user_restarts"] == 1, r


def test_followed_counts_only_the_answer_to_that_sample():
    """The measure itself: a sample decided on the previous sample's answer is stale, not
    followed; a NaN answer the filter saw as NaN is followed; no answer is neither."""
    answers = {0: [0.5], 1: [0.6], 2: [math.nan], 3: [0.7], 5: [0.9]}
    u_d = {0: 0.5, 1: 0.5, 2: math.nan, 3: 0.7, 4: math.nan, 5: 0.9}
    rec = follow_record(u_d, answers, 6)
    assert rec["followed"] == [True, False, True, True, False, True]
    assert rec["stale"] == [False, True, False, False, False, False]
    assert recovery_samples(rec["followed"], 4) == 1
    assert recovery_samples([True, False, False], 1) is None


def _example(name: str):
    import importlib.util
    spec = importlib.util.spec_from_file_location(name, REPO / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_examples_pi_law_stays_in_bounds_and_does_not_wind_up():
    """The law a user copies: u in [0, 1] whatever P_G0 is, no integral growth while saturated
    (else it would stay at a bound long after the error changed sign); both files hold the same."""
    for name in ("event_pi_controller", "periodic_pi_controller"):
        law = _example(name).PiLaw()
        us = [law.step(p) for p in [0.0] * 50]          # far below the setpoint: u saturates at 1
        assert us[-1] == 1.0 and all(0.0 <= u <= 1.0 for u in us)
        assert law.integral == 0.0                       # not integrated while saturated
        assert law.step(80.0) == 0.0                     # far above: u = 0 at once, not after unwinding
        assert law.step(law.setpoint) == law.u0          # on the setpoint: the baseline again
        assert 0.0 < law.step(34.0) < 1.0 and law.integral == 1.0   # unsaturated: it integrates
