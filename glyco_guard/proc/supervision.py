"""Start and stop child processes the way ROS 2 nodes need without `ros2 launch` (plain Python).

Why: there is no launch wheel, SIGINT to an rclpy node is occasionally not acted on (3 of
~67 SIGINTs to an idle recorder in development; a second signal stopped it; cf. ros2/rclpy#527), and tests must never leave processes behind or talk across
domains. So a child gets an explicit environment (its own `ROS_DOMAIN_ID`, LOCALHOST discovery, its
own log file), and `stop()` escalates SIGINT -> SIGTERM -> SIGKILL, signalling only that child's pid.

    env = ros_env(domain_id=7, log_dir=tmp)
    with Child([sys.executable, "-m", "audit_recorder.node", "--ros-args", ...], env=env,
               log_path=tmp / "recorder.log") as rec:
        ...
    rec.result  # StopResult(returncode=0, signal='SIGINT', peak_rss_kib=...)
"""
from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence


def ros_env(domain_id: int, *, base: Mapping[str, str] | None = None,
            log_dir: str | os.PathLike | None = None,
            extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for a ROS child: `base` (default os.environ) + domain id + loopback discovery."""
    env = dict(os.environ if base is None else base)
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    env.pop("ROS_LOCALHOST_ONLY", None)
    if log_dir is not None:
        env["ROS_LOG_DIR"] = str(log_dir)
    env.update(extra or {})
    return env


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM it if the supervisor dies (Linux PR_SET_PDEATHSIG), so a
    supervisor killed with SIGKILL leaves no orphaned nodes behind."""
    _set_parent_death_signal()


def _die_with_parent_sigint_deferred() -> None:
    """As `_die_with_parent`, and SIGINT blocked across exec: a SIGINT in the interpreter's first
    milliseconds stays pending instead of raising KeyboardInterrupt somewhere in its start-up;
    `glyco_ros.node_launcher` installs its handler, then unblocks (the pending signal is then
    delivered to that handler: a clean exit)."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    _set_parent_death_signal()


def _set_parent_death_signal() -> None:
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # 1 = PR_SET_PDEATHSIG
    except OSError:
        pass


_CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
SAMPLE_PERIOD_S = 0.5


@dataclass(frozen=True)
class StopResult:
    """How a child ended: its exit code (negative = killed by that signal number), the last signal
    `stop()` had to send (None if it had exited by itself), its peak RSS in KiB and its CPU seconds
    (user + system) as last sampled while it ran (None if never sampled), and its RSS at that last
    sample (VmRSS: whether memory taken by a spike was given back)."""

    returncode: int
    signal: str | None
    peak_rss_kib: int | None
    cpu_s: float | None = None
    rss_kib: int | None = None


class Child:
    """One supervised child process; output (stdout+stderr) goes to `log_path`."""

    def __init__(self, argv: Sequence[str], *, env: Mapping[str, str], log_path: str | os.PathLike,
                 cwd: str | os.PathLike | None = None, defer_sigint: bool = False) -> None:
        """`defer_sigint`: for `glyco_ros.node_launcher` children only (they install a handler)."""
        self.argv = list(argv)
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "ab")
        # own session: a Ctrl-C in the terminal reaches the supervisor, which then stops children in order
        self._proc = subprocess.Popen(self.argv, env=dict(env), cwd=cwd, stdout=self._log,
                                      stderr=subprocess.STDOUT, start_new_session=True,
                                      preexec_fn=_die_with_parent_sigint_deferred if defer_sigint
                                      else _die_with_parent)
        self._peak_rss_kib: int | None = None
        self._rss_kib: int | None = None
        self._cpu_s: float | None = None
        self._sampled_at = -float("inf")
        self.result: StopResult | None = None

    @property
    def pid(self) -> int:
        return self._proc.pid

    def poll(self) -> int | None:
        """Exit code, or None while running (sampling peak RSS and CPU on the way, at most every
        `SAMPLE_PERIOD_S`: the supervisor polls every child at every executor wake-up, and reading
        /proc each time was 17 % of its CPU in a lockstep run, measured with py-spy)."""
        if self._proc.poll() is None:
            now = time.monotonic()
            if now - self._sampled_at >= SAMPLE_PERIOD_S:
                self._sampled_at = now
                self.sample()
        return self._proc.poll()

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the child to exit by itself; raises subprocess.TimeoutExpired."""
        return self._proc.wait(timeout)

    def peak_rss_kib(self) -> int | None:
        """Peak resident set size (VmHWM) in KiB: live from /proc while running, else the last sample."""
        self.sample()
        return self._peak_rss_kib

    def sample(self) -> None:
        """Read peak RSS and CPU from /proc (kept when the child has exited)."""
        try:
            with open(f"/proc/{self._proc.pid}/status", encoding="ascii") as f:
                for line in f:
                    if line.startswith("VmHWM:"):
                        value = int(line.split()[1])
                        self._peak_rss_kib = max(value, self._peak_rss_kib or 0)
                    elif line.startswith("VmRSS:"):
                        self._rss_kib = int(line.split()[1])
                        break       # VmRSS follows VmHWM in /proc/PID/status
        except (OSError, ValueError):  # exited (or zombie without VmHWM): keep the last sample
            pass
        try:                           # utime + stime, fields 14 and 15 (after the command's ')')
            with open(f"/proc/{self._proc.pid}/stat", encoding="ascii", errors="replace") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            self._cpu_s = max((int(fields[11]) + int(fields[12])) / _CLOCK_TICKS, self._cpu_s or 0.0)
        except (OSError, ValueError, IndexError):
            pass

    @property
    def cpu_s(self) -> float | None:
        """CPU seconds (user + system) at the last sample (every `poll()` while it runs)."""
        return self._cpu_s

    def send_signal(self, sig: int) -> None:
        if self._proc.poll() is None:
            self._proc.send_signal(sig)

    def stop(self, timeout: float = 10.0, interrupted: bool = False) -> StopResult:
        """SIGINT, wait `timeout`; SIGTERM, wait `timeout`; SIGKILL. Idempotent. `interrupted`: the
        SIGINT was already sent (`stop_all`): wait for it, do not send it twice."""
        if self.result is not None:
            return self.result
        if self._proc.poll() is None:
            self.sample()                 # the last look at its RSS and CPU while it runs
        sent = "SIGINT" if interrupted else None
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if interrupted and sig == signal.SIGINT:
                try:
                    self._proc.wait(timeout)
                    break
                except subprocess.TimeoutExpired:
                    continue
            if self.poll() is not None:
                break
            self.send_signal(sig)
            sent = sig.name
            try:
                self._proc.wait(timeout)
                break
            except subprocess.TimeoutExpired:
                continue
        self._proc.wait()
        self._log.close()
        self.result = StopResult(self._proc.returncode, sent, self._peak_rss_kib,
                                 None if self._cpu_s is None else round(self._cpu_s, 2),
                                 self._rss_kib)
        return self.result

    def interrupt(self) -> None:
        """Send SIGINT now (the first step of `stop`), without waiting."""
        self.sample()
        self.send_signal(signal.SIGINT)

    def kill(self) -> StopResult:
        """SIGKILL now (crash simulation); no cleanup runs in the child."""
        self.sample()
        self.send_signal(signal.SIGKILL)
        self._proc.wait()
        self._log.close()
        self.result = StopResult(self._proc.returncode, "SIGKILL", self._peak_rss_kib)
        return self.result

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def __enter__(self) -> "Child":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def stop_all(children: Mapping[str, Child], timeout: float = 10.0) -> dict[str, StopResult]:
    """Stop several children at once: SIGINT to all, then wait for each (escalating per child as
    `Child.stop` does). Stopping them one after another costs the sum of their shutdowns."""
    for child in children.values():
        if child.result is None:
            child.interrupt()
    return {name: child.stop(timeout, interrupted=True) for name, child in children.items()}


def raise_if_one_exited(children: Mapping[str, Child]) -> None:
    """During start-up: a child that has already exited is an error naming it, its code and log."""
    for name, child in children.items():
        if child.poll() is not None:
            raise RuntimeError(f"node {name} exited during start-up with code {child.poll()} "
                               f"(log: {child.log_path}): {fatal_line(child.log_path)}")


def fatal_line(log_path: Path) -> str:
    """A node's own `FATAL: ...` line from its log (why it refused to start; glyco_ros.ros_main)."""
    try:
        lines = [ln for ln in Path(log_path).read_text(errors="replace").splitlines()
                 if ln.startswith("FATAL: ")]
    except OSError:
        lines = []
    return lines[-1].removeprefix("FATAL: ") if lines else f"see {log_path}"
