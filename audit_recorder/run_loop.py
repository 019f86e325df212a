"""The recorder's one thread: record until a stop is requested (recording waits, with an executor
tick for the cold path every SERVICE_PERIOD_S), then drain what DDS has already delivered.

Signals: SIGINT or SIGTERM sets a flag instead of rclpy's handlers, which would shut the context
down before the queues could be read; a second signal skips the drain."""
from __future__ import annotations

import signal
import time

from rclpy.executors import ShutdownException, TimeoutException

DRAIN_MAX_S = 2.0          # bound on the drain at a clean stop
DRAIN_IDLE_S = 0.05        # ... which ends once nothing arrived for this long
SERVICE_PERIOD_S = 0.1     # executor tick (parameters, timers) between recording waits
SERVICE_CALLBACKS_PER_TICK = 4


class StopRequest:
    """SIGINT/SIGTERM -> a flag the main loop polls (count > 1: stop without draining)."""

    def __init__(self) -> None:
        self.count = 0
        self._previous = {}

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum, frame) -> None:  # noqa: ARG002 - signal.signal signature
        self.count += 1


def tick(executor, max_callbacks: int = SERVICE_CALLBACKS_PER_TICK) -> None:
    """Run what the executor has ready (parameter requests, timers, QoS events) without waiting."""
    for _ in range(max_callbacks):
        try:
            handler, _, _ = executor.wait_for_ready_callbacks(timeout_sec=0.0)
        except (TimeoutException, ShutdownException):
            return
        handler()
        if handler.exception() is not None:
            raise handler.exception()


def serve(executor, node, stop: StopRequest) -> None:
    """Record until a stop is requested: recording waits, an executor tick every SERVICE_PERIOD_S."""
    while not stop.count:
        tick(executor)
        node.sync_if_due()
        deadline = time.monotonic() + SERVICE_PERIOD_S
        while not stop.count and (left := deadline - time.monotonic()) > 0:
            if node.take_loop.spin_once(left):
                if node.coalesce_s:  # let the rest of the burst arrive: one wake-up per burst
                    time.sleep(min(node.coalesce_s, max(0.0, deadline - time.monotonic())))


def drain(node, max_s: float = DRAIN_MAX_S, idle_s: float = DRAIN_IDLE_S,
          stop: StopRequest | None = None) -> int:
    """Take what DDS has already delivered: until nothing arrived for `idle_s`, at most `max_s`;
    returns the messages taken."""
    taken, deadline = 0, time.monotonic() + max_s
    while time.monotonic() < deadline and (stop is None or stop.count < 2):
        got = node.take_loop.spin_once(min(idle_s, max(0.0, deadline - time.monotonic())))
        if not got:
            break
        taken += got
    return taken
