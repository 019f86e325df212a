"""The predictive filter's settings (FilterConfig, its constraints) and its per-sample audit record
(FilterRecord): plain dataclasses, validated on construction, shared by the node and the in-process loop."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from perfusion_model.operating_point import Q_GLC_REF
from perfusion_model.reactor import STATE_NAMES

SOLVERS = {
    "sqp_qrqp": ("sqpmethod", "qrqp"),
    "sqp_qpoases": ("sqpmethod", "qpoases"),
    "sqp_osqp": ("sqpmethod", "osqp"),
    "sqp_daqp": ("sqpmethod", "daqp"),
    "ipopt": ("ipopt", None),
}
SHOOTING = ("condensed", "single", "multiple")
ESTIMATES = ("none", "one_step", "oracle")


@dataclass(frozen=True)
class ConstraintSpec:
    """One soft constraint: `signal <= upper` or `signal >= lower`, tightened by θ[theta_index]."""

    name: str
    signal: str                 # "q_glc" | "p_g0" | "state:<STATE_NAME>"
    bound: float
    sense: str                  # "upper" | "lower"
    theta_index: int = 0


DEFAULT_CONSTRAINTS = (ConstraintSpec("q_glc_max", "q_glc", Q_GLC_REF, "upper", 0),)


def _number(where: str, value, lo=-math.inf, hi=math.inf, integer=False):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{where}: must be a number, got {value!r}")
    if integer and int(value) != value:
        raise ValueError(f"{where}: must be an integer, got {value!r}")
    v = int(value) if integer else float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{where}: must be finite and in [{lo}, {hi}], got {value!r}")
    return v


@dataclass(frozen=True)
class FilterConfig:
    """Filter settings; `from_dict` validates a mapping and names the offending field."""

    horizon: int = 3
    sample_minutes: float = 5.0
    substeps: int = 1                       # RK4 steps per sample (1 matches the plant to ~3e-8)
    slack_weight: float = 1e8
    constraints: tuple = DEFAULT_CONSTRAINTS
    theta_min: float = 0.0      # a negative margin loosens the constraint: opt-in
    theta_max: float = 0.2      # of the default q_glc bound (1.67); a margin in other units sets its own
    theta_default: float = 0.0
    deadline_ms: float = 50.0
    fallback_input: float = 1.0
    solver: str = "sqp_qrqp"
    shooting: str = "condensed"             # condensed | single | multiple (see _build_solver)
    max_iter: int = 30
    feas_tol: float = 1e-7                  # signal units: slack below this counts as zero
    snap_tol: float = 1e-5                  # |u_0 - u_d| below this is re-checked with u_d itself
    tol_du: float = 1e-6                    # SQP stationarity; w·‖J‖·1e-16 makes 1e-9 unreachable
    proximal: float = 1e-4                  # SQP Hessian on all but u_0: damps steps, same KKT point
    jit: bool = False                       # single/multiple: jit the whole NLP (minutes to build)
    compile_kernels: bool = True            # compile the model kernels once, cached on disk
    glycosylation: dict = field(default_factory=dict)   # map for the "p_g0" signal
    # multiplicative plant-model mismatch m of every state's reaction term in the prediction (issue
    # #14): "none" = the paper (m = 1); "one_step" = estimated every sample from the last one-step
    # residual, clipped to [estimate_min, estimate_max], optionally smoothed (m <- s m_old + (1-s) m_new);
    # "oracle" = given by the caller (`filter(..., mismatch=m)`, the ceiling experiment)
    disturbance_estimate: str = "none"
    estimate_min: float = 0.2
    estimate_max: float = 2.0
    estimate_smoothing: float = 0.0

    @property
    def n_theta(self) -> int:
        return 1 + max(c.theta_index for c in self.constraints)

    @classmethod
    def from_dict(cls, d: dict | None, where: str = "filter") -> "FilterConfig":
        d = dict(d or {})
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {sorted(unknown)}")
        kw = {}
        for key, lo, hi, integer in (("horizon", 1, 500, True), ("sample_minutes", 1e-3, 1e4, False),
                                     ("substeps", 1, 100, True), ("slack_weight", 1e-6, 1e12, False),
                                     ("theta_min", -1e6, 1e6, False), ("theta_max", -1e6, 1e6, False),
                                     ("theta_default", -1e6, 1e6, False),
                                     ("deadline_ms", 1e-3, 1e7, False), ("fallback_input", 0.0, 1.0, False),
                                     ("max_iter", 1, 10000, True), ("feas_tol", 0.0, 1.0, False),
                                     ("snap_tol", 0.0, 1.0, False), ("tol_du", 1e-12, 1.0, False),
                                     ("proximal", 0.0, 1e3, False), ("estimate_min", 0.0, 1e3, False),
                                     ("estimate_max", 0.0, 1e3, False),
                                     ("estimate_smoothing", 0.0, 0.999, False)):
            if key in d:
                kw[key] = _number(f"{where}.{key}", d[key], lo, hi, integer)
        for key in ("jit", "compile_kernels"):
            if key in d:
                if not isinstance(d[key], bool):
                    raise ValueError(f"{where}.{key}: must be true or false, got {d[key]!r}")
                kw[key] = d[key]
        for key, allowed in (("solver", tuple(SOLVERS)), ("shooting", SHOOTING),
                             ("disturbance_estimate", ESTIMATES)):
            if key in d:
                if d[key] not in allowed:
                    raise ValueError(f"{where}.{key}: must be one of {list(allowed)}, got {d[key]!r}")
                kw[key] = d[key]
        if "glycosylation" in d:
            if not isinstance(d["glycosylation"], dict):
                raise ValueError(f"{where}.glycosylation: must be a mapping")
            kw["glycosylation"] = dict(d["glycosylation"])
        if "constraints" in d:
            kw["constraints"] = cls._constraints(d["constraints"], f"{where}.constraints")
        cfg = cls(**kw)
        if cfg.estimate_min > cfg.estimate_max:
            raise ValueError(f"{where}.estimate_min: {cfg.estimate_min} exceeds estimate_max {cfg.estimate_max}")
        if cfg.theta_min > cfg.theta_max:
            raise ValueError(f"{where}.theta_min: {cfg.theta_min} exceeds theta_max {cfg.theta_max}")
        if not cfg.theta_min <= cfg.theta_default <= cfg.theta_max:
            raise ValueError(f"{where}.theta_default: {cfg.theta_default} outside "
                             f"[{cfg.theta_min}, {cfg.theta_max}]")
        used = {c.theta_index for c in cfg.constraints}
        if used != set(range(cfg.n_theta)):
            raise ValueError(f"{where}.constraints: theta_index values {sorted(used)} must be 0..n-1")
        return cfg

    @staticmethod
    def _constraints(items, where: str) -> tuple:
        if not isinstance(items, (list, tuple)) or not items:
            raise ValueError(f"{where}: must be a non-empty list")
        out, names = [], set()
        for n, c in enumerate(items):
            w = f"{where}[{n}]"
            if not isinstance(c, dict):
                raise ValueError(f"{w}: must be a mapping")
            extra = set(c) - {"name", "signal", "upper", "lower", "theta_index"}
            if extra:
                raise ValueError(f"{w}: unknown field(s) {sorted(extra)}")
            name = c.get("name")
            if not isinstance(name, str) or not name or name in names:
                raise ValueError(f"{w}.name: must be a unique non-empty string, got {name!r}")
            names.add(name)
            sig = c.get("signal")
            ok = sig in ("q_glc", "p_g0") or (isinstance(sig, str) and sig.startswith("state:")
                                              and sig[6:] in STATE_NAMES)
            if not ok:
                raise ValueError(f"{w}.signal: must be q_glc, p_g0 or state:<one of {list(STATE_NAMES)}>,"
                                 f" got {sig!r}")
            if ("upper" in c) == ("lower" in c):
                raise ValueError(f"{w}: give exactly one of upper, lower")
            sense = "upper" if "upper" in c else "lower"
            bound = _number(f"{w}.{sense}", c[sense])
            idx = _number(f"{w}.theta_index", c.get("theta_index", 0), 0, 1000, integer=True)
            out.append(ConstraintSpec(name, sig, bound, sense, idx))
        return tuple(out)


@dataclass
class FilterRecord:
    """Everything needed to audit one filter call."""

    k: int
    u_d: float
    u_applied: float
    delta_u: float
    modified: bool
    certified: bool                 # u_applied is u_0 of a plan certified at this sample
    fallback: str                   # "none" | "plan" | "conservative"
    fallback_step: int              # index into the last certified plan (0 = certified now)
    failure: str                    # why the solve was not used ("" if it was)
    input_flags: list
    theta: list
    max_slack: float
    slack: dict                     # constraint name -> slack over i = 1..N
    predicted: dict                 # constraint name -> signal value over i = 1..N
    g_now: dict                     # constraint name -> g_j(x_k) + θ (i = 0, not controllable)
    planned: list
    solver_status: str
    iterations: int
    solve_ms: float                 # wall clock of the solver call
    total_ms: float                 # wall clock of the whole filter call
    mismatch: list = field(default_factory=list)   # m used in the prediction ([] = m = 1)
    estimate_ms: float = 0.0        # wall clock of the mismatch estimate (one_step)

    def as_dict(self) -> dict:
        return asdict(self)
