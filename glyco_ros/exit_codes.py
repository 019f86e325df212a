"""Exit codes of `glyco-guard run`, `glyco-guard serve` and the nodes: one mapping, for operators'
scripts (README "Exit codes"; `glyco-guard run --help`). No rclpy here: the supervisor reads it early."""
import signal

EXIT_OK = 0           # the run completed, no errors and no warnings
EXIT_DEGRADED = 1     # the run completed, with warnings or named errors (a node restarted, ...)
EXIT_FAILED = 2       # the run did not complete, or its record check failed
EXIT_USAGE = 64       # bad usage or configuration (sysexits' EX_USAGE): nothing was started
# the node refused what it was given to resume from (a state file it will not load): sysexits'
# EX_CONFIG; a restart would read the same file, so the supervisor does not respawn it
EXIT_REFUSED = 78


def exit_for_signal(name: str) -> int:
    """128 + N, the shell's convention: 130 for SIGINT, 143 for SIGTERM."""
    return 128 + int(signal.Signals[name])


def exit_for_status(status: str) -> int:
    """summary.json's `status` (ok | degraded | failed) as the exit code."""
    return {"ok": EXIT_OK, "degraded": EXIT_DEGRADED}.get(status, EXIT_FAILED)


TABLE = ((EXIT_OK, "ok: the run completed without errors or warnings"),
         (EXIT_DEGRADED, "degraded: the run completed, with warnings or named errors (summary.json)"),
         (EXIT_FAILED, "failed: the run did not complete, or its record check failed"),
         (EXIT_USAGE, "bad usage or configuration (nothing started)"),
         (EXIT_REFUSED, "refused state: the run or a node will not load what it was given to resume "
                        "from (a state file); not restarted"),
         (130, "stopped by SIGINT (128 + 2)"), (143, "stopped by SIGTERM (128 + 15)"))


def epilog() -> str:
    """The mapping as `--help` prints it."""
    return "exit codes:\n" + "\n".join(f"  {code:>3}  {text}" for code, text in TABLE)
