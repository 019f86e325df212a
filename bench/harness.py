"""What the benches share: summary figures, JSON output, a ROS domain and context of their own,
supervised children, and `glyco-guard run` as a child.

Why one module: the benches used to reach into each other's private functions and into the test
fixtures through `sys.path` edits, so changing a test helper could break a bench nobody runs in CI.
A bench is run from the repository root as `.venv/bin/python bench/NAME.py` (its folder is then on
the import path, so `import harness` is an ordinary import) after `bash scripts/setup.sh` (which
installs the packages, editable). ROS and process imports are made inside the functions that need
them, so a bench that never starts a process never loads rclpy.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

REPO = Path(__file__).resolve().parents[1]
# scripts the benches start as processes (never import): the test suite's talkers and clients
TEST_HELPERS = REPO / "test" / "helpers"


def figures_ms(ms: list[float], digits: int = 3) -> dict:
    """n, median, p95 and max of durations in ms (p95: the nearest rank below, as every bench used)."""
    s = sorted(ms)
    return {"n": len(s), "median_ms": round(statistics.median(s), digits),
            "p95_ms": round(s[int(0.95 * (len(s) - 1))], digits), "max_ms": round(s[-1], digits)}


def write_json(path: str | Path | None, data: Any) -> None:
    """Write a bench's figures (indented, newline-terminated); no path, no file."""
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(data, indent=2) + "\n")


def loopback_env(**extra: str) -> dict[str, str]:
    """This process's environment for a child that must find the repository's packages and keep
    discovery on loopback (what `glyco-guard run` and the tests use)."""
    return dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
                **extra)


@contextmanager
def domain() -> Iterator[int]:
    """A ROS_DOMAIN_ID no concurrent user of the machine holds (the tests' allocator)."""
    from glyco_guard.run.output import free_domain
    with free_domain() as did:
        yield did


@contextmanager
def ros_context(domain_id: int):
    """An rclpy Context and SingleThreadedExecutor of this process on `domain_id`, shut down after."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    executor = SingleThreadedExecutor(context=ctx)
    try:
        yield ctx, executor
    finally:
        executor.shutdown()
        rclpy.shutdown(context=ctx)


def start(argv: list[str], domain_id: int, tmp: Path, name: str, **extra_env: str):
    """`python argv...` as a supervised child on `domain_id` (log in tmp/<name>.log). A node started
    bare talks to this process's unsigned messages, so message authentication is off for it
    (GLYCO_GUARD_AUTH=off, logged by the node) unless a key file is given."""
    from glyco_guard.proc.supervision import Child, ros_env
    if "GLYCO_GUARD_KEY_FILE" not in extra_env and "GLYCO_GUARD_AUTH" not in extra_env:
        extra_env = dict(extra_env, GLYCO_GUARD_AUTH="off")
    env = ros_env(domain_id, log_dir=tmp / "ros_log", extra=extra_env)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    return Child([sys.executable, *argv], env=env, log_path=tmp / f"{name}.log", cwd=REPO)


def start_recorder(domain_id: int, tmp: Path, *ros_args: str, **extra_env: str):
    """The audit recorder node as a child (see `start`)."""
    return start(["-m", "audit_recorder.node", "--ros-args", *ros_args], domain_id, tmp, "recorder",
                 **extra_env)


def wait_until(predicate: Callable[[], bool], timeout: float = 30.0, interval: float = 0.05,
               spin=None) -> bool:
    """Poll (or spin the executor `spin`) until predicate() holds; False on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        if spin is not None:
            spin.spin_once(timeout_sec=interval)
        else:
            time.sleep(interval)
    return predicate()


def glyco_guard_run(out: Path, samples: int, *extra: str, scenario: str = "smoke",
                    timeout: float = 600.0) -> dict:
    """`glyco-guard run --scenario smoke --samples N --quiet` as a supervised child (it picks a free
    ROS_DOMAIN_ID, loopback only); its summary.json. Raises unless the run completed (ok/degraded)."""
    from glyco_guard.proc.supervision import Child
    env = loopback_env()
    env.pop("ROS_DOMAIN_ID", None)  # the run honours it: let it pick a free one
    out.mkdir(parents=True, exist_ok=True)
    run = Child([sys.executable, "-m", "glyco_guard.cli", "run", "--scenario", scenario,
                 "--samples", str(samples), "--quiet", "--out", str(out), *extra],
                env=env, log_path=out / "run.log", cwd=REPO)
    try:
        code = run.wait(timeout)
    except subprocess.TimeoutExpired:
        code = None
    finally:
        run.stop(timeout=20)
    if code not in (0, 1):        # ok or degraded: the run completed (glyco_ros/exit_codes.py)
        raise RuntimeError(f"glyco-guard run {' '.join(extra)} failed ({code}):\n"
                           f"{run.log_text()[-3000:]}")
    return json.loads((out / "summary.json").read_text())


def per_sample_ms(out: Path) -> list[float]:
    """Wall ms between consecutive samples of a run, from the supervisor's DIR/sample_times.json."""
    t = json.loads((out / "sample_times.json").read_text())["t"]
    return [(b - a) * 1e3 for a, b in zip(t, t[1:])]


def foxglove_client_class():
    """The Foxglove WebSocket client the live-view test uses (test/helpers/foxglove_ws_client.py),
    loaded from its file: one client for test and bench, without putting test/ on the import path."""
    import importlib.util
    path = TEST_HELPERS / "foxglove_ws_client.py"
    spec = importlib.util.spec_from_file_location("foxglove_ws_client", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("foxglove_ws_client", module)
    spec.loader.exec_module(module)
    return module.FoxgloveClient
