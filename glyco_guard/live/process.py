"""The live view as its own process: `LiveView` starts `python -m glyco_guard.live.process`, on the
caller's domain, and `main` is that process (READY/STATS/ERROR lines on its log).

Why its own process: the host process (the `glyco-guard run` supervisor, or `serve`) ticks the
lockstep loop; as a thread of it (`LiveViewServer`, the first version) the view shares the
supervisor's GIL on that critical path (it slowed the loop measurably, on a loaded machine; the
process removes the coupling by construction). The process runs at a lower CPU priority
(`lower_priority`: SCHED_IDLE when sampled, nice +10 when every message): the loop's nodes come first.
"""
from __future__ import annotations

import json
import threading
import time

from glyco_guard.live.pacer import DEFAULT_CPU_BUDGET_PCT
from glyco_guard.live.server import DEFAULT_PORT, DEFAULT_RATE_HZ, LiveViewServer

NICE = 10                 # the view's CPU priority below the graph's (a viewer can wait, the loop not)


class LiveView:
    """The live view as a child process on `context`'s ROS domain; same interface as the server.

    Returns once the child's channels are advertised and its port is bound (or raises RuntimeError with the
    child's reason: port taken, no foxglove-sdk). `env` = the environment the graph's nodes get
    (discovery settings!), default `ros_env(domain)`. `close()` stops it (SIGINT, then harder) and
    returns the child's stats (messages forwarded, its CPU)."""

    def __init__(self, domain: int, namespace: str, port: int = DEFAULT_PORT,
                 host: str = "127.0.0.1", limits: dict | None = None,
                 rate_hz: float = DEFAULT_RATE_HZ, env: dict | None = None, log_path=None,
                 start_timeout_s: float = 60.0, bag_root=None,
                 cpu_budget_pct: float = DEFAULT_CPU_BUDGET_PCT, u_desired_type: str | None = None):
        import sys
        import tempfile
        from pathlib import Path

        from glyco_guard.proc.supervision import Child, ros_env

        self.namespace, self.host = "/" + namespace.strip("/"), host
        self.source = "dds" if bag_root is None else "bag"
        env = dict(ros_env(domain) if env is None else env, ROS_DOMAIN_ID=str(domain))
        if log_path is None:
            log_path = Path(tempfile.mkdtemp(prefix="glyco_guard_live_")) / "live_view.log"
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
        self.log_path = Path(log_path)
        argv = [sys.executable, "-m", "glyco_guard.live.process", "--namespace", self.namespace,
                "--port", str(port), "--host", host, "--rate", str(rate_hz),
                "--limits", json.dumps(limits or {}), "--cpu-budget", str(cpu_budget_pct)]
        if bag_root is not None:
            argv += ["--bag-root", str(bag_root)]
        if u_desired_type:
            argv += ["--u-desired-type", u_desired_type]
        self._notice_path = self.log_path.with_name(self.log_path.stem + ".end")
        self._notice_path.unlink(missing_ok=True)
        argv += ["--end-notice", str(self._notice_path)]
        self._child = Child(argv, env=env, log_path=log_path)
        deadline = time.monotonic() + start_timeout_s
        ready = None
        while ready is None:
            text = self.log_path.read_text(errors="replace")
            ready = next((json.loads(line[6:]) for line in text.splitlines()
                          if line.startswith("READY ")), None)
            if ready is None and (self._child.poll() is not None or time.monotonic() > deadline):
                self._child.stop(timeout=5.0)
                why = [ln for ln in text.splitlines() if ln.startswith("ERROR ")]
                raise RuntimeError(why[-1][6:] if why else f"live view did not start (log: "
                                   f"{self.log_path}): {text[-500:]}")
            time.sleep(0.05)
        self.port, self._topics = int(ready["port"]), list(ready["topics"])
        self.report, self.prog = False, "glyco-guard run"
        self._stats = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    @property
    def topics(self) -> list[str]:
        return sorted(self._topics)

    def close(self, notice: str | None = None) -> dict:
        """Stop the view; its clients get `notice` (default: that the run has ended) as a
        status message, then the server's close."""
        if self._stats is None:
            self._notice_path.write_text(notice or f"{self.prog}: the run has ended; the live "
                                         f"view is closing (the audit bag is the complete record)")
            result = self._child.stop(timeout=5.0)
            lines = [ln for ln in self.log_path.read_text(errors="replace").splitlines()
                     if ln.startswith("STATS ")]
            self._stats = json.loads(lines[-1][6:]) if lines else {"exit": result.returncode}
            self._stats["peak_rss_mb"] = None if result.peak_rss_kib is None else \
                round(result.peak_rss_kib / 1024, 1)
            if self.report:
                print(f"{self.prog}: live view: " + json.dumps(self._stats), flush=True)
        return self._stats


def lower_priority(sampled: bool) -> str:
    """The view below the graph on the CPU; threads made afterwards inherit it. Sampled: SCHED_IDLE
    (Linux; no privilege needed): the view runs only on CPU no node wants and never preempts one
    on a wake-up, which nice +10 still does; a starved poll just forwards a newer message. Every
    message: nice +10 only, since it promises every message and must keep up under load."""
    import os
    if sampled and hasattr(os, "SCHED_IDLE"):
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            return "SCHED_IDLE"
        except OSError:
            pass
    os.nice(NICE)
    return f"nice +{NICE}"


def main(argv=None) -> int:
    """The live-view process: serve until SIGINT/SIGTERM, print READY/STATS/ERROR lines."""
    import argparse
    import signal

    parser = argparse.ArgumentParser(prog="python -m glyco_guard.live.process")
    parser.add_argument("--namespace", default="/perfusion")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ)
    parser.add_argument("--limits", default="{}")
    parser.add_argument("--cpu-budget", type=float, default=DEFAULT_CPU_BUDGET_PCT,
                        help="sampled mode: the view's CPU, %% of one core (0 = none)")
    parser.add_argument("--bag-root", default=None,
                        help="read the recorder's bags under this folder instead of DDS")
    parser.add_argument("--u-desired-type", default=None, help="the run's u_desired type")
    parser.add_argument("--end-notice", default=None, metavar="FILE",
                        help="at SIGINT/SIGTERM: the status text for the clients, read from FILE")
    args = parser.parse_args(argv)
    priority = lower_priority(sampled=args.rate > 0)  # before any thread exists (DDS, the SDK)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    ctx = None
    if args.bag_root is None:             # the bag source needs no ROS participant at all
        from glyco_guard.live.dds_source import open_context
        ctx = open_context()

    def shutdown() -> None:
        if ctx is not None:
            from glyco_guard.live.dds_source import close_context
            close_context(ctx)

    try:
        server = LiveViewServer(ctx, args.namespace, port=args.port, host=args.host,
                                limits=json.loads(args.limits), rate_hz=args.rate,
                                bag_root=args.bag_root, cpu_budget_pct=args.cpu_budget,
                                u_desired_type=args.u_desired_type)
    except Exception as exc:  # noqa: BLE001 - foxglove raises its own error types
        print(f"ERROR cannot serve on {args.host}:{args.port}: {exc}", flush=True)
        shutdown()
        return 2
    cpu_ready = time.process_time()
    print("READY " + json.dumps({"port": server.port, "topics": server.topics}), flush=True)
    while not stop.wait(0.5):
        pass
    notice = None
    if args.end_notice:
        try:
            from pathlib import Path
            notice = Path(args.end_notice).read_text().strip() or None
        except OSError:               # stopped by someone else than LiveView.close: the default
            pass
    stats = server.close(notice)
    # the whole process: Python, the SDK's server threads, DDS threads
    stats["process_serving_cpu_ms"] = round((time.process_time() - cpu_ready) * 1e3, 1)
    stats["priority"] = priority
    stats["process_serving_cpu_ms_per_message"] = round(
        stats["process_serving_cpu_ms"] / max(stats["forwarded"], 1), 4)
    print("STATS " + json.dumps(stats), flush=True)
    shutdown()
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())
