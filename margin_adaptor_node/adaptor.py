"""The constraint adaptor: FDSA learning, baseline, monitoring and re-learning as one ask/tell state machine.

Feed it one violation cost sample at a time with the θ actually in force; it answers with a new θ request
when it wants a change (None otherwise; `theta_request` always holds the standing request). Phases:

    learning (θ_j ± c_j windows of n_eval) → baseline (J* from n_monitor samples at θ*)
    → monitoring (windows of n_monitor) → on alarm: learning again from θ*, gains restarted at j = 1.

Re-learning restarts the gain sequence at j = 1 (the paper's "repeat Step 2-3"): a changed plant needs
the large early steps again, and continuing at j ≈ 10 would leave steps below ρ_learning from the start.

Samples under a θ other than the requested one (the filter may reject or delay a change), the optional
settle samples after each change, and non-finite costs or θ never enter a mean; they are counted.
With `monitor.signal: mismatch` each sample also carries the filter's mismatch estimate (mean |m̂ − 1|,
`tell(..., signal=)`); baseline and monitor windows keep it beside the cost and the alarm tests it
(J* and J_monitor stay cost means); a baseline or monitor sample without a finite one is counted and
enters no window.

With a state_path the complete state (learner, partial windows, baseline samples, counts, history) is
written atomically whenever a window closes, and every other sample is appended (flushed) to a
journal beside it; a restarted adaptor loads the snapshot, replays the journal through the same state
machine and continues mid-window with exactly the decisions the uninterrupted one would have made. A
state file that is not ours is never overwritten. Its settings: adaptor_config.py; the state file:
adaptor_state.py.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from .adaptor_config import AdaptorConfig
from .adaptor_state import STATE_FORMAT, STATE_VERSION, StateFileError, read_state_file, write_atomic
from .fdsa import FdsaLearner
from .monitor import band_of, check_window

PHASES = ("learning", "baseline", "monitoring")


def _journal_entry_ok(entry: dict) -> None:
    """A journal line's fields have their written types (NaN is allowed: a rejected cost or an
    unknown θ is journalled as such, counted and never averaged on replay)."""
    def num(v):
        return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))
    if not isinstance(entry.get("k", -1), int) or entry.get("k", -1) < -1:
        raise ValueError(f"field k: must be an integer >= -1, got {entry.get('k')!r}")
    if not num(entry["cost"]):
        raise ValueError(f"field cost: must be a number or null, got {entry['cost']!r}")
    theta = entry["theta"]
    if theta is not None and not (isinstance(theta, list) and all(num(t) for t in theta)):
        raise ValueError(f"field theta: must be a list of numbers or null, got {theta!r}")
    if not num(entry.get("s")):
        raise ValueError(f"field s: must be a number or null, got {entry.get('s')!r}")


# -------------------------------------------------------------------------------------------- adaptor

def _counts() -> dict:
    return {"samples": 0, "accepted": 0, "mismatched_theta": 0, "settle_discarded": 0,
            "rejected_cost": 0, "rejected_theta": 0, "rejected_signal": 0, "iterations": 0, "windows": 0, "alarms": 0,
            "episodes": 0, "unconverged_episodes": 0}


class Adaptor:
    """Ask/tell constraint adaptor. `Adaptor(config, state_path)` resumes if state_path exists."""

    def __init__(self, config: AdaptorConfig | None = None, state_path: str | os.PathLike | None = None):
        self.config = config if config is not None else AdaptorConfig()
        self.state_path = Path(state_path) if state_path is not None else None
        self._journal_file = None
        if self.state_path is not None and self.state_path.exists():
            payload = read_state_file(self.state_path)
            if not self._same_config(payload.get("config")):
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

    def _same_config(self, stored) -> bool:
        """The stored config equals ours once both have every key (a key added since, at its
        default, is the same configuration)."""
        try:
            return AdaptorConfig.from_dict(stored).to_dict() == self.config.to_dict()
        except ValueError:
            return False

    @classmethod
    def load(cls, state_path: str | os.PathLike) -> "Adaptor":
        """Resume from a state file with the configuration stored in it."""
        path = Path(state_path)
        payload = read_state_file(path)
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
        self.window_signal: list[float] = []   # monitor.signal "mismatch": the estimate beside each cost
        self.settle_left = self.config.settle_samples
        self.baseline: list[float] = []
        self.baseline_signal: list[float] = []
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
                "window_signal": self.window_signal, "baseline_signal": self.baseline_signal,
                "J_star": self.J_star, "J_monitor": self.J_monitor, "history": self.history,
                "last_sample": self.last_sample}

    def _restore(self, payload: dict) -> None:
        """The persisted state, every value checked (type, shape, finite, θ within the learner's
        bounds); a bad one is refused naming the file and the field (`state.request`)."""
        dim = self.config.fdsa.dim
        lo, hi = self.config.fdsa.bounds()
        field = "state"

        def theta(value, name: str) -> np.ndarray:
            nonlocal field
            field = f"state.{name}"
            t = np.asarray(value, float).reshape(dim)
            if not np.all(np.isfinite(t)) or np.any(t < lo - 1e-12) or np.any(t > hi + 1e-12):
                raise ValueError(f"θ {t.tolist()} outside [{lo.tolist()}, {hi.tolist()}]")
            return t

        def count(value, name: str, least: int = 0) -> int:
            nonlocal field
            field = f"state.{name}"
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"must be an integer >= {least}, got {value!r}")
            return value

        def floats(value, name: str) -> list[float]:
            nonlocal field
            field = f"state.{name}"
            return [float(v) for v in value]

        try:
            s = payload["state"]
            field = "state.phase"
            if s["phase"] not in PHASES:
                raise ValueError(f"unknown phase {s['phase']!r}")
            self.phase = s["phase"]
            self.counts = {**_counts(), **{k: count(v, f"counts.{k}") for k, v in s["counts"].items()}}
            field = "state.learner"
            self.learner = (FdsaLearner.from_dict(self.config.fdsa, s["learner"])
                            if s["learner"] is not None else None)
            if (self.learner is None) != (self.phase != "learning"):
                raise ValueError("learner state does not match the phase")
            if self.learner is not None:
                self.learner.theta = theta(self.learner.theta, "learner.theta")
                self.learner.points = [theta(p, f"learner.points[{i}]")
                                       for i, p in enumerate(self.learner.points)]
            self._request = theta(s["request"], "request")
            self.theta_star = (None if s["theta_star"] is None else theta(s["theta_star"], "theta_star"))
            self.window = floats(s["window"], "window")
            self.settle_left = count(s["settle_left"], "settle_left")
            self.baseline = floats(s["baseline"], "baseline")
            self.window_signal = floats(s.get("window_signal", []), "window_signal")
            self.baseline_signal = floats(s.get("baseline_signal", []), "baseline_signal")
            field = "state.J_star"
            self.J_star = None if s["J_star"] is None else float(s["J_star"])
            field = "state.J_monitor"
            self.J_monitor = None if s["J_monitor"] is None else float(s["J_monitor"])
            field = "state.history"
            self.history = {k: list(s["history"][k]) for k in ("iterations", "windows", "requests")}
            self.last_sample = count(s.get("last_sample", -1), "last_sample", least=-1)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise StateFileError(f"margin adaptor state file {self.state_path} has an invalid state in "
                                 f"field {field} ({type(exc).__name__}: {exc}); it is left "
                                 "untouched") from exc

    def _save(self) -> None:
        if self.state_path is not None:
            write_atomic(self.state_path, {"format": STATE_FORMAT, "version": STATE_VERSION,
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

    def tell(self, cost: float, theta_in_force, sample: int | None = None, signal: float | None = None):
        """Account one cost sample taken under theta_in_force; returns the new request if it changed.
        `sample`: the plant sample it came from, persisted so a restarted node resumes after it.
        `signal`: the filter's mismatch estimate for the same sample (read with monitor.signal
        "mismatch", ignored otherwise)."""
        if sample is not None:
            self.last_sample = int(sample)
        request, closed = self._account(cost, theta_in_force, signal)
        if self.state_path is not None:
            if closed:
                self._save()
            else:
                self._journal(cost, theta_in_force, signal)
        return request

    @property
    def _watches_signal(self) -> bool:
        return self.config.monitor.signal == "mismatch" and self.phase != "learning"

    def _account(self, cost, theta_in_force, signal=None):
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
        try:
            ok_signal = not self._watches_signal or math.isfinite(signal)
        except TypeError:
            ok_signal = False
        if not ok_cost:
            self.counts["rejected_cost"] += 1
        elif not ok_theta:
            self.counts["rejected_theta"] += 1
        elif not ok_signal:
            self.counts["rejected_signal"] += 1
        elif np.max(np.abs(theta - self._request)) > self.config.theta_tolerance:
            self.counts["mismatched_theta"] += 1
        elif self.settle_left > 0:
            self.settle_left -= 1
            self.counts["settle_discarded"] += 1
        else:
            self.counts["accepted"] += 1
            self.window.append(float(cost))
            if self._watches_signal:
                self.window_signal.append(float(signal))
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

    def _journal(self, cost, theta_in_force, signal=None) -> None:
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
        entry = {"n": self.counts["samples"], "cost": c, "theta": theta, "k": self.last_sample}
        if signal is not None:
            try:
                entry["s"] = float(signal)
            except (TypeError, ValueError):
                entry["s"] = None
        line = json.dumps(entry, allow_nan=True)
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
                _journal_entry_ok(entry)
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
            signal = entry.get("s")
            _, closed = self._account(cost if cost is not None else float("nan"),
                                      theta if theta is not None else float("nan"),
                                      float("nan") if "s" in entry and signal is None else signal)
            if closed:
                self._save()

    def _close_window(self) -> bool:
        window, self.window = self.window, []
        signal, self.window_signal = self.window_signal, []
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
            self.baseline, self.baseline_signal = window, signal
            self.J_star = float(np.mean(window))
            self.phase = "monitoring"
        else:
            episode = self.counts["episodes"] - 1
            mon = self.config.monitor
            entry = {"sample": self.counts["samples"], "episode": episode, "J_star": self.J_star,
                     "detector": mon.detector}
            if mon.signal == "mismatch":
                since = [w["S_monitor"] for w in self.history["windows"] if w["episode"] == episode]
                decision = check_window(self.baseline_signal, signal, mon, since)
                entry.update(decision.to_dict(), S_star=float(np.mean(self.baseline_signal)),
                             S_monitor=decision.J_monitor, J_monitor=float(np.mean(window)),
                             band=list(band_of(self.J_star, mon.rho_monitor)))
            else:
                since = [w["J_monitor"] for w in self.history["windows"] if w["episode"] == episode]
                decision = check_window(self.baseline, window, mon, since)
                entry.update(decision.to_dict())
            self.J_monitor = entry["J_monitor"]
            self.counts["windows"] += 1
            self.history["windows"].append(entry)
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
        last_window = self.history["windows"][-1] if self.history["windows"] else {}
        pair = (lambda v: v[0] if len(v) == 1 else v)
        return {"phase": self.phase,
                "j": self.learner.j if self.learner is not None else None,
                "theta_requested": self.theta_request, "theta_star": self._out(self.theta_star),
                "J_plus": pair(last["J_plus"]) if last else None,
                "J_minus": pair(last["J_minus"]) if last else None,
                "J_star": self.J_star, "J_monitor": self.J_monitor,
                # monitor.signal mismatch: the baseline and last window means the alarm tested
                "S_star": float(np.mean(self.baseline_signal)) if self.baseline_signal else None,
                "S_monitor": last_window.get("S_monitor"),
                "window_fill": len(self.window), "counts": dict(self.counts)}
