"""The one `main()` every glyco_guard node shares: the Jazzy idiom, with a start failure as exit 1.

rclpy.init / spin / (KeyboardInterrupt | ExternalShutdownException) / destroy_node / try_shutdown,
as in ros2/demos demo_nodes_py. A node that cannot start raises SystemExit with the parameter or
file named; that message and a non-zero exit code are what `glyco-guard run` reports. A node that
refuses what it was given to resume from (`StartRefused`: a state file it will not load) exits with
EXIT_REFUSED (78, sysexits' EX_CONFIG): a restart would read the same file, so the supervisor fails
the run at once instead of respawning it. The node is
spun by a TakeExecutor (glyco_ros/take_executor.py: one wait set, every ready entity per wake, off
rclpy's per-callback Python executor path), caller-aware, so its service callbacks (its parameter
services included) can ask `caller_identity.current_caller()` who sent the request.
"""
from __future__ import annotations

import sys

import rclpy
from rclpy.executors import ExternalShutdownException

from glyco_ros.exit_codes import EXIT_REFUSED
from glyco_ros.take_executor import TakeExecutor


class StartRefused(SystemExit):
    """The node will not start on the data it was given (a corrupt state file): a restart cannot help."""


def watchdog_period(timeout_s: float, resolution: float = 0.05, shortest_s: float = 0.01,
                    longest_s: float = 0.1) -> float:
    """Period of a node's timeout poll: a twentieth of the timeout, within [10 ms, 100 ms].

    Messages drive the work; the poll only notices silence, so it needs a resolution relative to
    the timeout, not a fixed 10 ms (each wake costs a wait-set build, ~0.5 ms of Python, on the
    cores the solver and the integrator share)."""
    return min(longest_s, max(shortest_s, float(timeout_s) * resolution))


def spin_node(node_class, args=None) -> int:
    rclpy.init(args=args)
    node = None
    executor = None
    try:
        node = node_class()
        executor = TakeExecutor()
        rclpy.spin(node, executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SystemExit as exc:
        print(f"FATAL: {exc}", file=sys.stderr, flush=True)
        return EXIT_REFUSED if isinstance(exc, StartRefused) else 1
    except Exception as exc:  # noqa: BLE001
        if not rclpy.ok() or "KeyboardInterrupt" in str(exc):
            # SIGINT/SIGTERM landed inside a C call: rclpy's handler shut the context down under
            # it, and the call fails with whatever it was doing (RCLError "context is invalid"
            # while the node is built; pybind11's "Unable to convert function return value" when
            # the KeyboardInterrupt hits a take; CasADi's "Error in Function::call ...
            # KeyboardInterrupt" inside a solve, seen before rclpy's context is down). The stop
            # was asked for: a clean exit, one line.
            when = "during start-up" if node is None else "while handling a callback"
            print(f"stopped {when} ({type(exc).__name__}: {exc})".splitlines()[0], file=sys.stderr,
                  flush=True)
            return 0
        raise
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        try:
            rclpy.try_shutdown()
        except Exception:  # noqa: BLE001 - a signal's handler shut it down between check and call
            if rclpy.ok():
                raise
    return 0
