"""The constraint adaptor: FDSA learning, baseline, monitoring and re-learning as one ask/tell state machine.

Feed it one violation cost sample at a time with the θ actually in force; it answers with a new θ request
when it wants a change (None otherwise; `theta_request` always holds the standing request). Phases:

    learning (θ_j ± c_j windows of n_eval) → baseline (J* from n_monitor samples at θ*)
    → monitoring (windows of n_monitor) → on alarm: learning again from θ*, gains restarted at j = 1.

Re-learning restarts the gain sequence at j = 1 (the paper's "repeat Step 2-3"): a changed plant needs
the large early steps again, and continuing at j ≈ 10 would leave steps below ρ_learning from the start.

Samples under a θ other than the requested one (the filter may reject or delay a change), the optional
settle samples after each change, and non-finite costs or θ never enter a mean; they are counted.

With a state_path the complete state (learner, partial windows, baseline samples, counts, history) is
written atomically whenever a window closes, and every other sample is appended (flushed) to a
journal beside it; a restarted adaptor loads the snapshot, replays the journal through the same state
machine and continues mid-window with exactly the decisions the uninterrupted one would have made. A
state file that is not ours is never overwritten.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .fdsa import BOUNDARIES, GRADIENTS, FdsaConfig, FdsaLearner
from .monitor import DETECTORS, SCALES, SIDES, MonitorConfig, check_window
from .violation_cost import PENALTIES, CostConfig

STATE_FORMAT = "glyco_guard.margin_adaptor.state"
STATE_VERSION = 1
PHASES = ("learning", "baseline", "monitoring")


class StateFileError(ValueError):
    """The state file cannot be resumed from (corrupt, foreign, or made with another config)."""


# --------------------------------------------------------------------------------------------- config

def _number(path, value, *, integer=False, gt=None, ge=None, lt=None):
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type or not math.isfinite(value):
        raise ValueError(f"{path}: must be a finite {'integer' if integer else 'number'}, got {value!r}")
    for bound, fails, word in ((gt, lambda b: value <= b, ">"), (ge, lambda b: value < b, ">="),
                               (lt, lambda b: value >= b, "<")):
        if bound is not None and fails(bound):
            raise ValueError(f"{path}: must be {word} {bound}, got {value!r}")
    return int(value) if integer else float(value)


def _choice(path, value, choices):
    if value not in choices:
        raise ValueError(f"{path}: must be one of {list(choices)}, got {value!r}")
    return value


def _bool(path, value):
    if not isinstance(value, bool):
        raise ValueError(f"{path}: must be true or false, got {value!r}")
    return value


def _margin(path, value):
    """A scalar margin stays a float; a list becomes a tuple of floats (vector θ)."""
    if isinstance(value, (list, tuple)):
        if not value:
            raise ValueError(f"{path}: must not be empty")
        return tuple(_number(f"{path}[{i}]", v) for i, v in enumerate(value))
    return _number(path, value)


def _section(cls, data, path, checks):
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: must be a mapping, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise ValueError(f"{path}.{key}: unknown key (known: {sorted(names)})")
    return cls(**{k: checks[k](f"{path}.{k}", v) for k, v in data.items()})


_FDSA_CHECKS = {
    "a": lambda p, v: _number(p, v, gt=0), "A": lambda p, v: _number(p, v, ge=0),
    "alpha": lambda p, v: _number(p, v, gt=0), "c": lambda p, v: _number(p, v, gt=0),
    "gamma": lambda p, v: _number(p, v, ge=0), "n_eval": lambda p, v: _number(p, v, integer=True, ge=1),
    "rho_learning": lambda p, v: _number(p, v, gt=0),
    "consecutive": lambda p, v: _number(p, v, integer=True, ge=1),
    "max_iterations": lambda p, v: _number(p, v, integer=True, ge=1),
    "theta0": _margin, "theta_min": _margin, "theta_max": _margin,
    "gradient": lambda p, v: _choice(p, v, GRADIENTS),
    "spsa_seed": lambda p, v: _number(p, v, integer=True, ge=0),
    "boundary": lambda p, v: _choice(p, v, BOUNDARIES),
    "interior_start": lambda p, v: _bool(p, v),
}
_MONITOR_CHECKS = {
    "n_monitor": lambda p, v: _number(p, v, integer=True, ge=2),
    "rho_monitor": lambda p, v: _number(p, v, gt=0, lt=1),
    "detector": lambda p, v: _choice(p, v, DETECTORS),
    "alpha": lambda p, v: _number(p, v, gt=0, lt=1),
    "baseline_windows": lambda p, v: _number(p, v, integer=True, ge=1),
    "batch_len": lambda p, v: _number(p, v, integer=True, ge=1),
    "cusum_k": lambda p, v: _number(p, v, ge=0),
    "cusum_horizon": lambda p, v: _number(p, v, integer=True, ge=1),
    "scale": lambda p, v: _choice(p, v, SCALES),
    "sides": lambda p, v: _choice(p, v, SIDES),
    "cusum_clip": lambda p, v: _number(p, v, ge=0),
}
_COST_CHECKS = {
    "lam": lambda p, v: _number(p, v, ge=0), "q_glc_ref": _number, "p_g0_opt": _number,
    "penalty": lambda p, v: _choice(p, v, PENALTIES),
}


def _check_margins(cfg: FdsaConfig, path: str) -> None:
    dim = cfg.dim
    for name in ("theta_min", "theta_max"):
        size = np.size(getattr(cfg, name))
        if size not in (1, dim):
            raise ValueError(f"{path}.{name}: must be a scalar or have {dim} entries like theta0, got {size}")
    lo, hi = cfg.bounds()
    theta0 = np.asarray(cfg.theta0, float)
    if np.any(lo >= hi):
        raise ValueError(f"{path}.theta_max: must be > theta_min, got {cfg.theta_max!r} <= {cfg.theta_min!r}")
    if np.any(theta0 < lo) or np.any(theta0 > hi):
        raise ValueError(f"{path}.theta0: must lie in [theta_min, theta_max], got {cfg.theta0!r}")


@dataclass(frozen=True)
class AdaptorConfig:
    fdsa: FdsaConfig = field(default_factory=FdsaConfig)
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    settle_samples: int = 0          # samples discarded after every θ change
    theta_tolerance: float = 1e-9    # |θ_in_force − θ_requested| up to this counts as "in force"

    @classmethod
    def from_dict(cls, data: dict | None, path: str = "margin_adaptor") -> "AdaptorConfig":
        """Build from the plain dict of the YAML section; ValueError names the offending field."""
        data = {} if data is None else data
        if not isinstance(data, dict):
            raise ValueError(f"{path}: must be a mapping, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        for key in data:
            if key not in known:
                raise ValueError(f"{path}.{key}: unknown key (known: {sorted(known)})")
        fdsa = _section(FdsaConfig, data.get("fdsa"), f"{path}.fdsa", _FDSA_CHECKS)
        _check_margins(fdsa, f"{path}.fdsa")
        kwargs = {
            "fdsa": fdsa,
            "monitor": _section(MonitorConfig, data.get("monitor"), f"{path}.monitor", _MONITOR_CHECKS),
            "cost": _section(CostConfig, data.get("cost"), f"{path}.cost", _COST_CHECKS),
        }
        mon = kwargs["monitor"]
        if mon.detector in ("batch_t", "cusum") and mon.n_monitor * mon.baseline_windows // mon.batch_len < 2:
            raise ValueError(f"{path}.monitor.baseline_windows: detector {mon.detector} needs a baseline "
                             f"of at least 2 batches of batch_len = {mon.batch_len} samples, got "
                             f"{mon.baseline_windows} x {mon.n_monitor}")
        if "settle_samples" in data:
            kwargs["settle_samples"] = _number(f"{path}.settle_samples", data["settle_samples"],
                                               integer=True, ge=0)
        if "theta_tolerance" in data:
            kwargs["theta_tolerance"] = _number(f"{path}.theta_tolerance", data["theta_tolerance"], ge=0)
        return cls(**kwargs)

    def to_dict(self) -> dict:
        """Plain JSON-able dict that from_dict accepts (tuples become lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


# -------------------------------------------------------------------------------------------- adaptor

def _write_atomic(path: Path, payload: dict) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _read_state_file(path: Path) -> dict:
    try:
        payload = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StateFileError(f"margin adaptor state file {path} cannot be read as JSON ({exc}); "
                             "it is left untouched - move it away to start fresh") from exc
    if not isinstance(payload, dict) or payload.get("format") != STATE_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise StateFileError(f"{path} is not a margin adaptor state file (format tag {found!r}, "
                             f"expected {STATE_FORMAT!r}); it is left untouched")
    if payload.get("version") != STATE_VERSION:
        raise StateFileError(f"margin adaptor state file {path} has version {payload.get('version')!r}, "
                             f"this adaptor reads version {STATE_VERSION}; it is left untouched")
    return payload


def _counts() -> dict:
    return {"samples": 0, "accepted": 0, "mismatched_theta": 0, "settle_discarded": 0,
            "rejected_cost": 0, "rejected_theta": 0, "iterations": 0, "windows": 0, "alarms": 0,
            "episodes": 0, "unconverged_episodes": 0}


class Adaptor:
    """Ask/tell constraint adaptor. `Adaptor(config, state_path)` resumes if state_path exists."""

    def __init__(self, config: AdaptorConfig | None = None, state_path: str | os.PathLike | None = None):
        self.config = config if config is not None else AdaptorConfig()
        self.state_path = Path(state_path) if state_path is not None else None
        self._journal_file = None
        if self.state_path is not None and self.state_path.exists():
            payload = _read_state_file(self.state_path)
            if payload.get("config") != self.config.to_dict():
                raise StateFileError(f"margin adaptor state file {self.state_path} was written with a "
                                     "different configuration; it is left untouched - move it away to "
                                     "start fresh or use Adaptor.load() to resume with its own config")
            self._restore(payload)
            self._replay_journal()
        else:
            if self.state_path is not None and self.journal_path.exists():
                raise StateFileError(f"margin adaptor journal {self.journal_path} exists without its "
                                     f"state file {self.state_path}; it is left untouched - move it "
                                     "away to start fresh")
            self._fresh()
            self._save()

    @classmethod
    def load(cls, state_path: str | os.PathLike) -> "Adaptor":
        """Resume from a state file with the configuration stored in it."""
        path = Path(state_path)
        payload = _read_state_file(path)
        try:
            config = AdaptorConfig.from_dict(payload.get("config"))
        except ValueError as exc:
            raise StateFileError(f"margin adaptor state file {path}: bad stored config: {exc}") from exc
        return cls(config, path)

    # ----- state
    def _fresh(self) -> None:
        self.phase = "learning"
        self.counts = _counts()
        self.counts["episodes"] = 1
        self.learner: FdsaLearner | None = FdsaLearner(self.config.fdsa, self.config.fdsa.theta0, 0)
        self._request = self.learner.current_point.copy()
        self.theta_star: np.ndarray | None = None
        self.window: list[float] = []
        self.settle_left = self.config.settle_samples
        self.baseline: list[float] = []
        self.J_star: float | None = None
        self.J_monitor: float | None = None
        self.history: dict = {"iterations": [], "windows": [], "requests": [[0, self._request.tolist()]]}
        self.last_sample = -1          # the plant sample of the last cost told (-1: none, or not given)

    def _state(self) -> dict:
        return {"phase": self.phase, "counts": self.counts,
                "learner": self.learner.to_dict() if self.learner is not None else None,
                "request": self._request.tolist(),
                "theta_star": None if self.theta_star is None else self.theta_star.tolist(),
                "window": self.window, "settle_left": self.settle_left, "baseline": self.baseline,
                "J_star": self.J_star, "J_monitor": self.J_monitor, "history": self.history,
                "last_sample": self.last_sample}

    def _restore(self, payload: dict) -> None:
        dim = self.config.fdsa.dim
        try:
            s = payload["state"]
            if s["phase"] not in PHASES:
                raise ValueError(f"unknown phase {s['phase']!r}")
            self.phase = s["phase"]
            self.counts = {**_counts(), **{k: int(v) for k, v in s["counts"].items()}}
            self.learner = (FdsaLearner.from_dict(self.config.fdsa, s["learner"])
                            if s["learner"] is not None else None)
            if (self.learner is None) != (self.phase != "learning"):
                raise ValueError("learner state does not match the phase")
            self._request = np.asarray(s["request"], float).reshape(dim)
            self.theta_star = (None if s["theta_star"] is None
                               else np.asarray(s["theta_star"], float).reshape(dim))
            self.window = [float(v) for v in s["window"]]
            self.settle_left = int(s["settle_left"])
            self.baseline = [float(v) for v in s["baseline"]]
            self.J_star = None if s["J_star"] is None else float(s["J_star"])
            self.J_monitor = None if s["J_monitor"] is None else float(s["J_monitor"])
            self.history = {k: list(s["history"][k]) for k in ("iterations", "windows", "requests")}
            self.last_sample = int(s.get("last_sample", -1))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise StateFileError(f"margin adaptor state file {self.state_path} has an invalid state "
                                 f"({type(exc).__name__}: {exc}); it is left untouched") from exc

    def _save(self) -> None:
        if self.state_path is not None:
            _write_atomic(self.state_path, {"format": STATE_FORMAT, "version": STATE_VERSION,
                                            "config": self.config.to_dict(), "state": self._state()})

    # ----- API
    def _out(self, theta: np.ndarray | None):
        if theta is None:
            return None
        return float(theta[0]) if np.ndim(self.config.fdsa.theta0) == 0 else tuple(theta.tolist())

    @property
    def theta_request(self):
        """The θ the adaptor wants in force now (float for a scalar margin, tuple for a vector)."""
        return self._out(self._request)

    def ask(self):
        return self.theta_request

    def tell(self, cost: float, theta_in_force, sample: int | None = None):
        """Account one cost sample taken under theta_in_force; returns the new request if it changed.
        `sample`: the plant sample it came from, persisted so a restarted node resumes after it."""
        if sample is not None:
            self.last_sample = int(sample)
        request, closed = self._account(cost, theta_in_force)
        if self.state_path is not None:
            if closed:
                self._save()
            else:
                self._journal(cost, theta_in_force)
        return request

    def _account(self, cost, theta_in_force):
        """The state machine proper: (new request or None, whether a window closed)."""
        self.counts["samples"] += 1
        try:
            ok_cost = math.isfinite(cost)
        except TypeError:
            ok_cost = False
        try:
            theta = np.asarray(theta_in_force, float).reshape(self.config.fdsa.dim)
            ok_theta = bool(np.all(np.isfinite(theta)))
        except (TypeError, ValueError):
            ok_theta = False
        if not ok_cost:
            self.counts["rejected_cost"] += 1
        elif not ok_theta:
            self.counts["rejected_theta"] += 1
        elif np.max(np.abs(theta - self._request)) > self.config.theta_tolerance:
            self.counts["mismatched_theta"] += 1
        elif self.settle_left > 0:
            self.settle_left -= 1
            self.counts["settle_discarded"] += 1
        else:
            self.counts["accepted"] += 1
            self.window.append(float(cost))
            mon = self.config.monitor
            needed = (self.config.fdsa.n_eval if self.phase == "learning" else
                      mon.n_monitor * mon.baseline_windows if self.phase == "baseline" else mon.n_monitor)
            if len(self.window) >= needed:
                changed = self._close_window()
                return (self.theta_request if changed else None), True
        return None, False

    # ----- persistence: snapshot at every window close, a journal line for every other sample
    @property
    def journal_path(self) -> Path:
        return self.state_path.with_name(self.state_path.name + ".journal")

    def _journal(self, cost, theta_in_force) -> None:
        """Append this sample's inputs (flushed: a killed process loses at most the sample in
        flight). An atomic snapshot per sample would cost ~3-12 ms on ext4 (rename over an existing
        file forces a flush); the journal is replayed through the same state machine on resume."""
        try:
            theta = np.asarray(theta_in_force, float).ravel().tolist()
        except (TypeError, ValueError):
            theta = None
        try:
            c = float(cost)
        except (TypeError, ValueError):
            c = None
        line = json.dumps({"n": self.counts["samples"], "cost": c, "theta": theta,
                           "k": self.last_sample}, allow_nan=True)
        if self._journal_file is None:
            self._journal_file = open(self.journal_path, "a")
        self._journal_file.write(line + "\n")
        self._journal_file.flush()

    def _replay_journal(self) -> None:
        """Re-apply the samples journalled after the snapshot (a torn last line is the sample that
        was in flight when the process died, and is dropped)."""
        if not self.journal_path.exists():
            return
        lines = self.journal_path.read_text().split("\n")
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
                n, cost, theta = int(entry["n"]), entry["cost"], entry["theta"]
            except (ValueError, KeyError, TypeError) as exc:
                if i == len(lines) - 1:
                    break                          # torn final line: the in-flight sample
                raise StateFileError(f"margin adaptor journal {self.journal_path} line {i + 1} is "
                                     f"corrupt ({exc}); it is left untouched") from exc
            if n <= self.counts["samples"]:
                continue                           # already in the snapshot
            if n != self.counts["samples"] + 1:
                raise StateFileError(f"margin adaptor journal {self.journal_path} line {i + 1}: sample "
                                     f"{n} follows {self.counts['samples']}; it is left untouched")
            self.last_sample = int(entry.get("k", self.last_sample))
            _, closed = self._account(cost if cost is not None else float("nan"),
                                      theta if theta is not None else float("nan"))
            if closed:
                self._save()

    def _close_window(self) -> bool:
        window, self.window = self.window, []
        previous = self._request
        if self.phase == "learning":
            record = self.learner.tell_mean(float(np.mean(window)))
            if record is not None:
                record["sample"] = self.counts["samples"]
                self.history["iterations"].append(record)
                self.counts["iterations"] += 1
            if self.learner.done:
                self.counts["unconverged_episodes"] += int(self.learner.exhausted)
                self.theta_star = self.learner.theta.copy()
                self.learner = None
                self.phase = "baseline"
                self._request = self.theta_star.copy()
            else:
                self._request = self.learner.current_point.copy()
        elif self.phase == "baseline":
            self.baseline = window
            self.J_star = float(np.mean(window))
            self.phase = "monitoring"
        else:
            episode = self.counts["episodes"] - 1
            since = [w["J_monitor"] for w in self.history["windows"] if w["episode"] == episode]
            decision = check_window(self.baseline, window, self.config.monitor, since)
            self.J_monitor = decision.J_monitor
            self.counts["windows"] += 1
            self.history["windows"].append({"sample": self.counts["samples"], "episode": self.counts["episodes"] - 1,
                                            "J_star": self.J_star, "detector": self.config.monitor.detector,
                                            **decision.to_dict()})
            if decision.triggered:
                self.counts["alarms"] += 1
                self.learner = FdsaLearner(self.config.fdsa, self.theta_star, self.counts["episodes"])
                self.counts["episodes"] += 1
                self.phase = "learning"
                self._request = self.learner.current_point.copy()
        changed = bool(np.any(self._request != previous))
        if changed:
            self.settle_left = self.config.settle_samples
            self.history["requests"].append([self.counts["samples"], self._request.tolist()])
        return changed

    def status(self) -> dict:
        """Compact summary for a status topic."""
        last = self.history["iterations"][-1] if self.history["iterations"] else None
        pair = (lambda v: v[0] if len(v) == 1 else v)
        return {"phase": self.phase,
                "j": self.learner.j if self.learner is not None else None,
                "theta_requested": self.theta_request, "theta_star": self._out(self.theta_star),
                "J_plus": pair(last["J_plus"]) if last else None,
                "J_minus": pair(last["J_minus"]) if last else None,
                "J_star": self.J_star, "J_monitor": self.J_monitor,
                "window_fill": len(self.window), "counts": dict(self.counts)}
