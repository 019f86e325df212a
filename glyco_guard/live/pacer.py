"""When the sampled live view polls next: a rate, bounded by a CPU budget. Plain Python, no ROS."""
from __future__ import annotations

import time

DEFAULT_CPU_BUDGET_PCT = 1.0   # of one core, the view process's CPU in sampled mode (PollPacer)
MIN_RATE_HZ = 1.0         # the budget never slows the view below this (it does not go dark)


class PollPacer:
    """When the sampled view polls next: at most `rate_hz`, and spaced so that the view's CPU
    (`cpu()`, the view process's: the poll itself and the SDK's sends it causes) stays within
    `budget_pct` of one core, but never slower than `min_rate_hz`.

    Why a CPU budget, not only a rate: a poll's cost grows with what it finds (the bag bytes
    since the last poll, the messages and clients it forwards to), so a fixed rate costs a fast
    lockstep loop more than a real-time plant, where a poll finds one sample per 5 minutes. On
    the 2-core VM any CPU the view takes slows a CPU-bound loop about one for one (measured), so
    the budget is what bounds the view's cost per sample. Each gap is the CPU spent over the
    previous cycle divided by the budget; `over_budget` counts the polls whose cost the floor
    rate could not fit (reported: the view then costs more than its budget)."""

    def __init__(self, rate_hz: float, budget_pct: float | None = DEFAULT_CPU_BUDGET_PCT,
                 min_rate_hz: float = MIN_RATE_HZ, clock=time.monotonic, cpu=time.process_time):
        self.period = 1.0 / rate_hz
        self.max_period = max(self.period, 1.0 / min_rate_hz)
        self.budget = (budget_pct or 0.0) / 100.0
        self._clock, self._cpu = clock, cpu
        self.restart()

    def restart(self) -> None:
        """Count from now (the view's start-up, imports and channels, is not its polling)."""
        self._start = self._next = self._clock()
        self._cpu_start = self._cpu_last = self._cpu()
        self.polls = self.over_budget = 0

    def wait_s(self) -> float:
        return max(0.0, self._next - self._clock())

    def polled(self, began: float) -> None:
        """After a poll that began at `began` (clock()): when the next one is due."""
        now, cpu = self._clock(), self._cpu()
        spent, self._cpu_last = cpu - self._cpu_last, cpu
        self.polls += 1
        gap = self.period
        if self.budget:
            need = spent / self.budget
            if need > self.max_period:
                self.over_budget += 1
            gap = min(max(gap, need), self.max_period)
        self._next = max(began + gap, now)   # never a burst of polls to catch up after a stall

    def stats(self) -> dict:
        wall = max(self._clock() - self._start, 1e-9)
        return {"cpu_budget_pct": self.budget * 100.0, "polls": self.polls,
                "mean_poll_hz": round(self.polls / wall, 2), "over_budget_polls": self.over_budget,
                "cpu_pct": round(100.0 * (self._cpu() - self._cpu_start) / wall, 2)}
