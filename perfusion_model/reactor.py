"""Perfusion reactor mass balances around the Hagrot kinetics: the one model definition.

States x (22): the 21 extracellular metabolites (mM, model order) and mAb. Xv is held constant by
the bleed, so biomass is not a state. Time is in days inside the model.

  dc_i/dt = D (c_in,i - c_i) + Xv q_i(c) m_i       (m = 1 nominal; the plant perturbs m)
  dmAb/dt = -D mAb + Xv q_mAb(c) m_mAb

The filter's prediction model and the simulator both call `ReactorModel.rhs` (through CasADi
Functions built here), so the nominal model is the plant with m = 1 and no delay.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .kinetics import Kinetics
from .model_data import BIOMASS, GLC, MAB, METABOLITES, WMAX_SCALE, ModelData, load_model_data

STATE_NAMES = tuple(m for m in METABOLITES if m != "Biomass")   # 21 metabolites + mAb
N_STATES = len(STATE_NAMES)
STATE_GLC = STATE_NAMES.index("Glc")
MINUTES_PER_DAY = 1440.0

# The documented reconstruction (docs/paper_deviations.md): ILRO base medium, Gln 15, Asp 8, Lac 0.
DEFAULT_MEDIUM = {"Ile": 4.0, "Leu": 4.0, "Met": 2.0, "Phe": 2.5, "Thr": 4.0, "Trp": 3.0, "Tyr": 3.0,
                  "Val": 5.0, "Lys": 4.0, "Ser": 5.0, "Asn": 8.0, "Pro": 4.0, "NH4": 2.5, "Lac": 0.0,
                  "Gly": 1.0, "Cys": 2.0, "Ala": 0.0, "Gln": 15.0, "Glu": 5.0, "Asp": 8.0}


class ConfigError(ValueError):
    """A configuration value is missing or invalid; the message names the field."""


def _positive(name: str, value, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ConfigError(f"{name}: must be {'>= 0' if allow_zero else '> 0'} and finite, got {value!r}")
    return v


@dataclass(frozen=True)
class ReactorConfig:
    """Reactor constants (paper Table 1) and the feed medium; u mixes the two glucose media."""

    volume: float = 1.0                 # RV
    flow: float = 1.0                   # F_in = F_out, RV/day
    xv: float = 100.0                   # viable cells, mM (held by the bleed)
    glucose_low: float = 10.0           # mM in the low-glucose medium (u = 1)
    glucose_high: float = 50.0          # mM in the high-glucose medium (u = 0)
    guard_eps: float = 0.01             # positivity guard, mM (0 disables it)
    medium: dict = field(default_factory=lambda: dict(DEFAULT_MEDIUM))   # non-glucose, mM

    @classmethod
    def from_dict(cls, d: dict | None, where: str = "reactor") -> "ReactorConfig":
        d = dict(d or {})
        unknown = set(d) - {"volume", "flow", "xv", "glucose_low", "glucose_high", "guard_eps", "medium"}
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}")
        kw = {}
        for key in ("volume", "flow", "xv", "glucose_low", "glucose_high"):
            if key in d:
                kw[key] = _positive(f"{where}.{key}", d[key])
        if "guard_eps" in d:
            kw["guard_eps"] = _positive(f"{where}.guard_eps", d["guard_eps"], allow_zero=True)
        if "medium" in d:
            medium = d["medium"]
            if not isinstance(medium, dict):
                raise ConfigError(f"{where}.medium: must be a mapping of metabolite -> mM")
            names = [m for m in STATE_NAMES if m not in ("Glc", "mAb")]
            missing = [m for m in names if m not in medium]
            if missing:
                raise ConfigError(f"{where}.medium.{missing[0]}: missing concentration")
            extra = set(medium) - set(names)
            if extra:
                raise ConfigError(f"{where}.medium: unknown metabolite(s) {sorted(extra)} "
                                  "(glucose comes from glucose_low/glucose_high and u)")
            kw["medium"] = {m: _positive(f"{where}.medium.{m}", medium[m], allow_zero=True)
                            for m in names}
        return cls(**kw)


class ReactorModel:
    """The perfusion model: symbolic right-hand side, integrators and measurement maps."""

    def __init__(self, config: ReactorConfig | None = None, data: ModelData | None = None):
        self.config = config or ReactorConfig()
        self.data = data or load_model_data()
        self.kinetics = Kinetics(self.data, self.config.guard_eps)
        cfg = self.config
        base = np.array([cfg.medium.get(m, 0.0) for m in STATE_NAMES])
        self._feed_base = base           # glucose and mAb entries are 0 here
        x = ca.SX.sym("x", N_STATES)
        u = ca.SX.sym("u")
        m = ca.SX.sym("m", N_STATES)
        q = self.kinetics.specific_rates(self._kinetic_input(x))
        q_states = ca.vertcat(q[:BIOMASS], q[MAB])
        c_in = ca.SX.sym("c_in", N_STATES)
        dilution = cfg.flow / cfg.volume
        xdot = dilution * (c_in - x) + cfg.xv * q_states * m
        self.balance_fn = ca.Function("balance", [x, c_in, m], [xdot], ["x", "c_in", "m"], ["xdot"])
        feed = ca.DM(base) + ca.DM(np.eye(N_STATES)[:, STATE_GLC]) * self.glucose_feed(u)
        self.rhs_fn = ca.Function("rhs", [x, u, m], [self.balance_fn(x, feed, m)], ["x", "u", "m"],
                                  ["xdot"])
        # consumption rate actually realised (per cell), with the perturbation m of glucose's term
        q_glc_cell = -WMAX_SCALE * q[GLC] * m[STATE_GLC]
        self.rates_fn = ca.Function("rates", [x, m], [q_glc_cell, q[BIOMASS], q], ["x", "m"],
                                    ["q_glc", "mu", "q"])

    @staticmethod
    def _kinetic_input(x):
        """The 23-species concentration vector: biomass and mAb enter the kinetics as 0."""
        zero = ca.SX(1, 1) if isinstance(x, ca.SX) else ca.MX(1, 1)
        return ca.vertcat(x[:BIOMASS], zero, zero)

    def glucose_feed(self, u):
        """Feed glucose (mM) for the fraction u of low-glucose medium."""
        return self.config.glucose_low * u + self.config.glucose_high * (1 - u)

    def rk4_function(self, substeps: int, name: str = "rk4") -> ca.Function:
        """F(x, u, m, dt_days) -> x after dt with `substeps` classic RK4 steps (inputs held)."""
        x = ca.SX.sym("x", N_STATES)
        u = ca.SX.sym("u")
        m = ca.SX.sym("m", N_STATES)
        dt = ca.SX.sym("dt")
        h = dt / substeps
        xk = x
        for _ in range(substeps):
            k1 = self.rhs_fn(xk, u, m)
            k2 = self.rhs_fn(xk + h / 2 * k1, u, m)
            k3 = self.rhs_fn(xk + h / 2 * k2, u, m)
            k4 = self.rhs_fn(xk + h * k3, u, m)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function(name, [x, u, m, dt], [xk], ["x", "u", "m", "dt"], ["xf"])

    def q_glc(self, x, m=None) -> float:
        """Glucose consumption rate in pmol/(cell day) (10.81 |q_Glc|)."""
        m = np.ones(N_STATES) if m is None else m
        return float(self.rates_fn(x, m)[0])

    def steady_state(self, u: float, x0=None, feed=None) -> np.ndarray:
        """Nominal steady state for a constant u (or an explicit feed vector): integrate, then Newton."""
        c_in = self.feed_vector(u) if feed is None else np.asarray(feed, dtype=float)
        x = np.array(x0 if x0 is not None else c_in, dtype=float)
        integrate, newton = self._steady_solvers()
        for _ in range(60):                      # 60 x 2 days: the slowest mode is ~1 day (1/D)
            x_new = np.array(integrate(x, c_in)).ravel()
            converged = np.max(np.abs(x_new - x)) < 1e-9
            x = x_new
            if converged:
                break
        return np.array(newton(x, c_in)).ravel()

    def feed_vector(self, u: float) -> np.ndarray:
        """Feed concentrations (mM) of the states for the fraction u of low-glucose medium."""
        c_in = self._feed_base.copy()
        c_in[STATE_GLC] = self.glucose_feed(u)
        return c_in

    def _steady_solvers(self):
        """cvodes over 2 days and a Newton root finder, both with the feed as a parameter (built once)."""
        if not hasattr(self, "_ss_solvers"):
            x = ca.SX.sym("x", N_STATES)
            c_in = ca.SX.sym("c_in", N_STATES)
            ones = ca.DM.ones(N_STATES)
            xdot = self.balance_fn(x, c_in, ones)
            integ = ca.integrator("ss_int", "cvodes", {"x": x, "p": c_in, "ode": xdot}, 0.0, 2.0,
                                  {"abstol": 1e-11, "reltol": 1e-10})
            g = ca.Function("g", [x, c_in], [xdot])
            root = ca.rootfinder("ss_root", "newton", g, {"abstol": 1e-13, "max_iter": 50})
            self._ss_solvers = (lambda x0, p: integ(x0=x0, p=p)["xf"], root)
        return self._ss_solvers
