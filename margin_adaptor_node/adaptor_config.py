"""The adaptor's settings: FDSA, monitor and cost sections, each field checked with its path named."""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field

import numpy as np

from .fdsa import BOUNDARIES, GRADIENTS, FdsaConfig
from .monitor import DETECTORS, SCALES, SIDES, SIGNALS, MonitorConfig
from .violation_cost import PENALTIES, CostConfig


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
    "signal": lambda p, v: _choice(p, v, SIGNALS),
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
