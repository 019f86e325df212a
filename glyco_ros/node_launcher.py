"""`python -m glyco_ros.node_launcher MODULE [--ros-args ...]`: start a node so that a stop request
during its start-up is a clean exit.

Why: a node's first imports (rclpy, CasADi, SciPy) take seconds on a cold machine. Python's default
SIGINT handler raises KeyboardInterrupt wherever the interpreter is, so a supervisor that stops the
graph then sees a traceback and exit code -2/1 from a node that did nothing wrong. Here SIGINT and
SIGTERM are caught before anything heavy is imported and end the process with code 0 and one line;
once the node calls `rclpy.init` its own handlers take over (and `spin_node` exits 0 on them too).
This module imports nothing but the standard library.
"""
from __future__ import annotations

import importlib
import os
import signal
import sys


def _stop_during_start_up(signum, _frame) -> None:
    print(f"{sys.argv[0]}: {signal.Signals(signum).name} during start-up: stopped before running",
          file=sys.stderr, flush=True)
    os._exit(0)      # nothing to clean up yet: no context, no files of ours open


def main() -> int:
    if len(sys.argv) < 2:
        print("usage: python -m glyco_ros.node_launcher MODULE [--ros-args ...]", file=sys.stderr)
        return 2
    module = sys.argv[1]
    signal.signal(signal.SIGINT, _stop_during_start_up)
    signal.signal(signal.SIGTERM, _stop_during_start_up)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})   # blocked by the supervisor
    sys.argv = [module] + sys.argv[2:]
    node_main = importlib.import_module(module).main
    # from here the node owns the signals: rclpy.init installs its handlers; until then a stop is
    # still a clean exit (SIGTERM reverts to the default so rclpy's chaining sees the usual action)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return int(node_main() or 0)
    except KeyboardInterrupt:      # SIGINT in the instant between the imports and rclpy.init
        print(f"{module}: interrupted during start-up", file=sys.stderr, flush=True)
        return 0


if __name__ == "__main__":
    sys.exit(main())
