"""Where a run's CPU goes, per process: start-up (imports, CasADi builds, discovery, readiness: all
up to the first sample) apart from the steady loop (CPU per sample after a warm-up), with each
process's resident set at the end of the window, the supervisor's included.

summary.json's `cpu_ms_per_sample` divides each process's whole CPU (start-up included) by the
samples: in a 600-sample run start-up was 30-40 % of it, so it reads as the loop's cost and is not;
`cpu_steady_ms_per_sample` is the loop's. Read from /proc/<pid>/stat (utime + stime: every thread)
at three moments, so the cost is three reads per process per run.
"""
from __future__ import annotations

import os
from typing import Callable, Mapping

SUPERVISOR = "supervisor"
WARMUP_FRACTION = 0.10
WARMUP_MIN_SAMPLES = 50
WARMUP_RULE = "from sample max(50, 10 % of the run), at most half the run, to the last sample"
_TICKS = os.sysconf("SC_CLK_TCK")
_PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 2**20


def warmup_samples(samples: int) -> int:
    """The first sample of the steady window (WARMUP_RULE)."""
    return min(max(WARMUP_MIN_SAMPLES, int(samples * WARMUP_FRACTION)), samples // 2)


def cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system, all threads) of a live process; None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _TICKS
    except (OSError, ValueError, IndexError):
        return None


def rss_mb(pid: int) -> float | None:
    """Resident set now (MB); None if the process is gone."""
    try:
        with open(f"/proc/{pid}/statm", encoding="ascii") as f:
            return round(int(f.read().split()[1]) * _PAGE_MB, 1)
    except (OSError, ValueError, IndexError):
        return None


class LoopCpu:
    """Marks taken by the supervisor's loop at the first sample, at the warm-up sample and at the
    end; `pids()` gives the run's local processes by name (a respawned one: a new pid, and its
    window figure is None: the window would mix two processes)."""

    def __init__(self, samples: int, pids: Callable[[], Mapping[str, int]], first_sample: int = 0) -> None:
        """`first_sample`: a resumed run's first (its warm-up counts from there)."""
        self.warm_k = first_sample + warmup_samples(samples - first_sample)
        self._pids = pids
        self.marks: dict[str, tuple[int, dict[str, tuple[int, float | None]]]] = {}

    def _look(self) -> dict[str, tuple[int, float | None]]:
        procs = dict(self._pids(), **{SUPERVISOR: os.getpid()})
        return {name: (pid, cpu_s(pid)) for name, pid in procs.items()}

    def at_sample(self, k: int, end: bool = False) -> None:
        """Called at every wake-up of the loop with the latest sample (cheap until a mark is due)."""
        if k >= 0 and "start" not in self.marks:
            self.marks["start"] = (k, self._look())
        if k >= self.warm_k and "warm" not in self.marks:
            self.marks["warm"] = (k, self._look())
        if end and "end" not in self.marks and "warm" in self.marks:
            self.marks["end"] = (k, self._look())
            self.rss = {name: rss_mb(pid) for name, (pid, _) in self.marks["end"][1].items()}

    def summary(self) -> dict:
        out: dict = {"cpu_startup_s": None, "cpu_steady_ms_per_sample": None,
                     "cpu_steady_ms_per_sample_total": None,
                     "cpu_steady_window": {"rule": WARMUP_RULE, "from_sample": self.warm_k,
                                           "to_sample": None},
                     "rss_mb_at_window_end": None}
        if "start" in self.marks:
            out["cpu_startup_s"] = {n: None if c is None else round(c, 2)
                                    for n, (_, c) in self.marks["start"][1].items()}
        if "warm" in self.marks and "end" in self.marks:
            (k0, a), (k1, b) = self.marks["warm"], self.marks["end"]
            out["cpu_steady_window"].update(from_sample=k0, to_sample=k1)
            per = {}
            for name, (pid, c1) in b.items():
                pid0, c0 = a.get(name, (None, None))
                ok = pid0 == pid and None not in (c0, c1) and k1 > k0
                per[name] = round((c1 - c0) * 1e3 / (k1 - k0), 2) if ok else None
            known = [v for v in per.values() if v is not None]
            out["cpu_steady_ms_per_sample"] = per
            out["cpu_steady_ms_per_sample_total"] = round(sum(known), 2) if known else None
            out["rss_mb_at_window_end"] = self.rss
        return out
