"""Helpers for tests that run real ROS 2 processes (imported explicitly; not a conftest).

One ROS_DOMAIN_ID per test from domain_coordinator, loopback-only discovery, children started and
always stopped through glyco_guard.proc.supervision.
"""
from __future__ import annotations

import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

from glyco_guard.run.output import free_domain
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

from glyco_guard.proc.supervision import Child, ros_env

REPO = Path(__file__).resolve().parents[1]
HELPERS = REPO / "test" / "helpers"


@contextmanager
def domain() -> Iterator[int]:
    """A ROS_DOMAIN_ID no concurrent test holds."""
    with free_domain() as did:
        yield did


def child_env(domain_id: int, log_dir: Path, **extra: str) -> dict[str, str]:
    """A node started bare by a test talks to the test's own unsigned messages: message
    authentication explicitly off (GLYCO_GUARD_AUTH=off, logged by the node) unless the test gives
    a key file (GLYCO_GUARD_KEY_FILE=...). `glyco-guard run` children always get the run's key."""
    if "GLYCO_GUARD_KEY_FILE" not in extra and "GLYCO_GUARD_AUTH" not in extra:
        extra = dict(extra, GLYCO_GUARD_AUTH="off")
    env = ros_env(domain_id, log_dir=log_dir, extra=extra)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    return env


def start(argv: list[str], domain_id: int, tmp: Path, name: str, **extra_env: str) -> Child:
    """Start `python argv...` in the repo with a ROS env; log in tmp/<name>.log."""
    return Child([sys.executable, *argv], env=child_env(domain_id, tmp / "ros_log", **extra_env),
                 log_path=tmp / f"{name}.log", cwd=REPO)


def start_recorder(domain_id: int, tmp: Path, *ros_args: str, **extra_env: str) -> Child:
    return start(["-m", "audit_recorder.node", "--ros-args", *ros_args], domain_id, tmp, "recorder",
                 **extra_env)


@contextmanager
def ros_context(domain_id: int) -> Iterator[tuple[Context, SingleThreadedExecutor]]:
    """An rclpy Context + executor of this test process on `domain_id`."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    executor = SingleThreadedExecutor(context=ctx)
    try:
        yield ctx, executor
    finally:
        executor.shutdown()
        rclpy.shutdown(context=ctx)


def wait_until(predicate: Callable[[], bool], timeout: float = 30.0, interval: float = 0.05,
               spin: SingleThreadedExecutor | None = None) -> bool:
    """Poll (or spin `spin`) until predicate() holds; False on timeout (a hang guard, not a benchmark)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        if spin is not None:
            spin.spin_once(timeout_sec=interval)
        else:
            time.sleep(interval)
    return predicate()


def run_cli(out: Path, *args: str, timeout: float = 300.0, expect_code: int | tuple | None = None,
            extra_env: dict | None = None) -> dict:
    """`glyco-guard run --out out args...` as a supervised child (it picks its own ROS_DOMAIN_ID);
    on a hang it is stopped (SIGINT first, so it stops its own nodes), never left behind.
    `expect_code` None: the exit code must be the one the summary's status maps to (ok 0,
    degraded 1, failed 2: glyco_ros.exit_codes); the caller asserts the status it expects."""
    import json
    import subprocess
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
               **(extra_env or {}))
    if "ROS_DOMAIN_ID" not in (extra_env or {}):  # the run honours it: let it pick a free one
        env.pop("ROS_DOMAIN_ID", None)
    out.mkdir(parents=True, exist_ok=True)
    run = Child([sys.executable, "-m", "glyco_guard.cli", "run", "--out", str(out), "--quiet", *args],
                env=env, log_path=out / "run.log", cwd=REPO)
    try:
        code = run.wait(timeout)
    except subprocess.TimeoutExpired:
        run.stop(timeout=20)
        raise AssertionError(f"glyco-guard run hung:\n{run.log_text()[-3000:]}")
    finally:
        run.stop(timeout=20)
    if expect_code is not None:
        assert code in (expect_code if isinstance(expect_code, tuple) else (expect_code,)), \
            (code, run.log_text()[-3000:])
    summary = json.loads((out / "summary.json").read_text())
    if expect_code is None:
        from glyco_ros.exit_codes import exit_for_status
        assert code == exit_for_status(summary["status"]), (code, summary["status"], run.log_text()[-3000:])
    return summary
