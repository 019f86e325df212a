"""The predictive filter's input checks: each returns the value (or flags why not) so that `filter`
never raises for a bad x, u_d, m or θ; `set_theta` and the config raise for the same reasons."""
from __future__ import annotations

import math

import numpy as np


def check_theta(theta, config):
    """θ as an array of n_theta, or a string saying why not."""
    try:
        t = np.atleast_1d(np.asarray(theta, dtype=float)).ravel()
    except (TypeError, ValueError):
        return f"not numeric: {theta!r}"
    if t.size == 1 and config.n_theta > 1:
        t = np.full(config.n_theta, t[0])
    if t.size != config.n_theta:
        return f"needs {config.n_theta} values, got {theta!r}"
    if not np.all(np.isfinite(t)):
        return f"non-finite: {theta!r}"
    lo, hi = config.theta_min, config.theta_max
    if np.any(t < lo) or np.any(t > hi):
        return f"{theta!r} outside [theta_min, theta_max] = [{lo}, {hi}]"
    return t


def as_array(x, n, name, flags):
    try:
        a = np.asarray(x, dtype=float).ravel()
    except (TypeError, ValueError):
        flags.append(f"{name} not numeric")
        return None
    if a.size != n:
        flags.append(f"{name} has {a.size} entries, needs {n}")
    elif not np.all(np.isfinite(a)):
        flags.append(f"{name} non-finite")
    return a


def as_scalar(u, flags):
    try:
        v = float(u)
    except (TypeError, ValueError):
        flags.append(f"u_d not numeric: {u!r}")
        return float("nan")
    if not math.isfinite(v):
        flags.append(f"u_d non-finite: {u!r}")
    elif not 0.0 <= v <= 1.0:
        flags.append(f"u_d {v!r} outside [0, 1]")
    return v
