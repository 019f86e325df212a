"""spin_node's exit code: a stop signal that lands inside a C call is a clean stop, a real error is not.

CasADi converts a KeyboardInterrupt raised during a solve into RuntimeError("Error in
Function::call ... KeyboardInterrupt"), and it can surface before rclpy's handler has shut the
context down (seen in CI: the filter exited 1 on the run's SIGTERM mid-solve)."""
import pytest

from glyco_ros.ros_main import spin_node


class _FailsAtStart:
    def __init__(self, message: str):
        raise RuntimeError(message)


def test_an_interrupt_inside_a_solver_call_exits_cleanly(capsys):
    casadi_text = ("Error in Function::call for 'pf' [Sqpmethod] at .../casadi/core/function.cpp:514:\n"
                   "KeyboardInterrupt")
    assert spin_node(lambda: _FailsAtStart(casadi_text), args=[]) == 0
    assert "stopped during start-up (RuntimeError" in capsys.readouterr().err


def test_any_other_error_is_raised():
    with pytest.raises(RuntimeError, match="a real bug"):
        spin_node(lambda: _FailsAtStart("a real bug"), args=[])
