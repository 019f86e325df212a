"""The one `main()` every glyco_guard node shares: the Jazzy idiom, with a start failure as exit 1.

rclpy.init / spin / (KeyboardInterrupt | ExternalShutdownException) / destroy_node / try_shutdown,
as in ros2/demos demo_nodes_py. A node that cannot start raises SystemExit with the parameter or
file named; that message and a non-zero exit code are what `glyco-guard run` reports.
"""
from __future__ import annotations

import sys

import rclpy
from rclpy.executors import ExternalShutdownException


def spin_node(node_class, args=None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = node_class()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SystemExit as exc:
        print(f"FATAL: {exc}", file=sys.stderr, flush=True)
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
