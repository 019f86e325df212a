"""The supervisor's per-sample record, streamed to `DIR/samples.jsonl` as the run goes.

Why: kept in memory, what the supervisor hears per sample (the plant's measurement, the filter's
answer, the adaptor's state) grew its RSS with every sample, without bound over a long run
(bench/soak.py measures it; docs/performance.md). Now every accepted message is one JSON line, handed to the kernel
(one write(2), no buffer of ours) when it arrives: memory stays flat, and a supervisor killed
mid-run leaves every line up to its last message (for `--resume`, or anyone reading a run that
ended without a summary.json). At the end, `read()` loads the file into columns indexed by sample
for summary.json, trajectory.csv, sample_times.json and the case study.

One line per message, the sample index under the kind's name first (non-finite numbers as null):

    {"measurement": 12, "t_min": 60.0, "q_glc": 1.21, ..., "u_applied": 0.85, "input_source": 0, ...}
    {"filter": 12, "u_d": 0.86, "u_applied": 0.85, "theta": 0.0, "modified": false,
     "certified": true, "fallback": "none", "wall": 5231.77, "plan": [0.85, 0.86]}
    {"adaptor": 12, "phase": "learning", "theta": 0.0, "windows": 0, ...}

A sample's first measurement counts (the supervisor writes no latched repeat); a sample's last
filter or adaptor status counts (a later answer replaces an earlier one), as in the bag. `wall` is
the supervisor's steady clock (s) at the filter status's arrival. For sample k of the trajectory
the filter's line k pairs with measurement k + 1 (the plant's state after applying input k; its
`u_applied` and `input_source` say what the plant applied, docs/ros_graph.md). `plan` is the plan
the filter sent with its answer (what the plant's gate may apply next); every filter line counts for
the input check (`input_record`: a restarted filter may answer a sample twice).

If a write fails (a full disk), the line and every later one are held in memory (`held`) and
`flush_held()` tries again at the end (after the run's disk reserve is freed); `read()` reads the
file and the held lines, so the summary stays complete either way.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

FILE = "samples.jsonl"
KINDS = ("measurement", "filter", "adaptor")
MEASUREMENT_KEYS = ("t_min", "q_glc", "p_g0", "q_glc_nominal", "p_g0_true", "mu", "u_applied",
                    "delay_min", "disturbance_scale", "input_source")
FILTER_KEYS = ("u_d", "u_applied", "theta", "modified", "certified", "fallback", "wall", "early")
ADAPTOR_KEYS = ("phase", "theta", "windows", "alarms", "iterations", "J_star", "J_monitor")
NO_ANSWER = "no answer"      # `fallback` of a sample the filter did not answer (trajectory.csv)


def _finite_or_none(v):
    return v if not isinstance(v, float) or math.isfinite(v) else None


class SampleLog:
    """Append-only writer of samples.jsonl (one write(2) per line; see the module docstring)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND,
                                       0o644)
        self._size = 0
        self.held: list[bytes] | None = None     # lines not on disk (a write failed)
        self.error: str | None = None            # why the first write failed

    def write(self, kind: str, sample: int, values: dict) -> None:
        row = {kind: int(sample), **{k: _finite_or_none(v) for k, v in values.items()}}
        line = (json.dumps(row, separators=(",", ":")) + "\n").encode()
        if self.held is None and self._write(line):
            return
        if self.held is None:
            self.held = []
        self.held.append(line)

    def _write(self, data: bytes) -> bool:
        if self._fd is None:
            return False
        try:
            n = os.write(self._fd, data)
            if n == len(data):
                self._size += n
                return True
            os.ftruncate(self._fd, self._size)       # a torn line: cut it, keep the file whole
            why = f"short write ({n} of {len(data)} bytes)"
        except OSError as exc:
            why = exc.strerror or str(exc)
            try:
                os.ftruncate(self._fd, self._size)
            except OSError:
                pass
        if self.error is None:
            self.error = f"cannot write {self.path}: {why}"
        return False

    def flush_held(self) -> bool:
        """Write the held lines (if any); True when the file is complete."""
        if self.held is None:
            return True
        if self._write(b"".join(self.held)):
            self.held = None
            return True
        return False

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def read(self) -> Samples:
        return read(self.path, self.held or ())


def _rows(path: Path | None, held: Iterable[bytes]) -> Iterator[dict]:
    """The rows of the file, then the held lines; a torn last line (a killed writer) is skipped."""
    if path is not None and path.exists():
        with path.open("rb") as fh:
            for line in fh:
                try:
                    yield json.loads(line)
                except ValueError:
                    if line.endswith(b"\n"):
                        raise ValueError(f"{path}: unreadable line {line[:80]!r}") from None
    for line in held:
        yield json.loads(line)


def _num(v) -> float:
    return math.nan if v is None else float(v)


@dataclass
class Samples:
    """The per-sample record as columns indexed by sample: index k holds sample k (NaN, False,
    '' or NO_ANSWER where nothing came). Arrays span 0 .. last measured sample + 1; filter and
    adaptor statuses beyond that only count (`filter_ks`, `adaptor_count`)."""

    measured: np.ndarray          # bool: a measurement of sample k came
    m: dict                       # MEASUREMENT_KEYS -> float array
    answered: np.ndarray          # bool: a filter status of sample k came
    f: dict                       # FILTER_KEYS -> array (fallback: object)
    adapted: np.ndarray           # bool: an adaptor status of sample k came
    a: dict                       # ADAPTOR_KEYS -> array (phase: object)
    filter_ks: np.ndarray         # every sample with a filter status, ascending (also beyond)
    filter_walls: np.ndarray      # their arrival times (s, steady clock)
    adaptor_count: int            # samples with an adaptor status (also beyond)

    @property
    def measurement_count(self) -> int:
        return int(self.measured.sum())

    def trajectory_ks(self) -> np.ndarray:
        """The samples k the plant stepped: measurement k and k + 1 both came."""
        return np.flatnonzero(self.measured[:-1] & self.measured[1:])


def from_rows(rows: Callable[[], Iterable[dict]]) -> Samples:
    """Columns from the rows `rows()` yields (called twice: the size first, then the values)."""
    last = -1
    for row in rows():
        if "measurement" in row:
            last = max(last, int(row["measurement"]))
    n = last + 2
    measured, answered, adapted = (np.zeros(n, dtype=bool) for _ in range(3))
    m = {k: np.full(n, math.nan) for k in MEASUREMENT_KEYS}
    f = {k: np.full(n, math.nan) for k in ("u_d", "u_applied", "theta", "wall")}
    f.update(modified=np.zeros(n, dtype=bool), certified=np.zeros(n, dtype=bool),
             early=np.zeros(n, dtype=bool), fallback=np.full(n, NO_ANSWER, dtype=object))
    a = {k: np.full(n, math.nan) for k in ADAPTOR_KEYS if k != "phase"}
    a["phase"] = np.full(n, "", dtype=object)
    beyond_f: dict[int, float] = {}      # filter statuses past the measured range: k -> wall
    beyond_a: set[int] = set()
    words: dict[str, str] = {}           # one str object per distinct label
    for row in rows():
        if "measurement" in row:
            k = int(row["measurement"])
            if not measured[k]:
                measured[k] = True
                for key in MEASUREMENT_KEYS:
                    m[key][k] = _num(row.get(key))
        elif "filter" in row:
            k = int(row["filter"])
            if k >= n:
                beyond_f[k] = _num(row.get("wall"))
                continue
            answered[k] = True
            for key in ("u_d", "u_applied", "theta", "wall"):
                f[key][k] = _num(row.get(key))
            f["modified"][k], f["certified"][k] = bool(row.get("modified")), bool(row.get("certified"))
            f["early"][k] = bool(row.get("early"))
            fb = str(row.get("fallback", ""))
            f["fallback"][k] = words.setdefault(fb, fb)
        elif "adaptor" in row:
            k = int(row["adaptor"])
            if k >= n:
                beyond_a.add(k)
                continue
            adapted[k] = True
            for key in ADAPTOR_KEYS:
                if key != "phase":
                    a[key][k] = _num(row.get(key))
            phase = str(row.get("phase", ""))
            a["phase"][k] = words.setdefault(phase, phase)
    ks = np.flatnonzero(answered)
    extra = sorted(beyond_f)
    return Samples(measured=measured, m=m, answered=answered, f=f, adapted=adapted, a=a,
                   filter_ks=np.concatenate([ks, np.array(extra, dtype=int)]),
                   filter_walls=np.concatenate([f["wall"][ks], [beyond_f[k] for k in extra]]),
                   adaptor_count=int(adapted.sum()) + len(beyond_a))


def read(path: Path | None, held: Iterable[bytes] = ()) -> Samples:
    """samples.jsonl (and lines held in memory after a failed write) as columns."""
    held = list(held)
    return from_rows(lambda: _rows(path, held))


@dataclass(frozen=True)
class Answer:
    """One answer of the filter as record_check reads it: the input and the plan it sent."""
    u_applied: float
    plan: tuple


def input_record(path: Path | None, held: Iterable[bytes] = ()) -> tuple[dict, dict]:
    """(sample -> the plant's first measurement's u_applied and input_source, sample -> every
    filter answer to it, in arrival order): what record_check.check_inputs compares."""
    measurement: dict[int, dict] = {}
    answers: dict[int, list[Answer]] = {}
    for row in _rows(path, held):
        if "measurement" in row:
            k = int(row["measurement"])
            if k not in measurement:
                measurement[k] = {"u_applied": _num(row.get("u_applied")),
                                  "input_source": _num(row.get("input_source"))}
        elif "filter" in row:
            answers.setdefault(int(row["filter"]), []).append(
                Answer(_num(row.get("u_applied")), tuple(_num(v) for v in row.get("plan") or ())))
    return measurement, answers
