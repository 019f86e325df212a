"""The perfusion plant: 5-min samples of the reactor model with the paper's uncertainties.

Uncertainty (paper §"Uncertainties"), all from one seeded generator so a seed fixes the trajectory
bit for bit, and all scaled by `disturbance_scale` (the paper later cuts them by 30 %):
- each state's reaction term is multiplied by (1 + nu), nu ~ U(-a, a) per state, redrawn every
  `state_noise_hold_min` (paper: a = 0.05, 0.5 min); an optional second, slower component
  (`slow_noise`, `slow_noise_hold_min`) models the slowly varying plant-model mismatch the paper
  names but does not quantify (used only by calibrated scenarios, 0 = off);
- an input delay delta ~ U(0, input_delay_max_min) per sample: the previous input acts until delta;
- additive P_G0 measurement noise U(-b, b) percentage points per sample (paper: b = 0.5);
- optional relative input uncertainty U(-r, r) per sample (open-loop vs feedback study: r = 0.1).
The draws per sample are fixed in number and order, so the realisation does not depend on u, nor on
the state: `restore()` replays the draws of samples 0..k-1 without integrating (a small part of
a step's cost, so a long run resumes in seconds) and continues a stopped run from a recorded state with exactly the disturbances the
uninterrupted run would have had (given the disturbance_scale each sample was stepped with).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from perfusion_model.glycosylation import glycosylation_map
from perfusion_model.model_data import GLC, WMAX_SCALE
from perfusion_model.reactor import (MINUTES_PER_DAY, N_STATES, STATE_GLC, STATE_NAMES, ConfigError, ReactorConfig,
                      ReactorModel)

SAMPLE_MINUTES = 5.0


@dataclass(frozen=True)
class UncertaintyConfig:
    """Magnitudes and correlation times of the plant's uncertainties (see module docstring)."""

    state_noise: float = 0.05
    state_noise_hold_min: float = 0.5
    slow_noise: float = 0.0
    slow_noise_hold_min: float = 60.0
    pg0_noise: float = 0.5
    input_delay_max_min: float = 0.5
    input_uncertainty: float = 0.0
    disturbance_scale: float = 1.0
    # the measured q_glc is the realised uptake (perturbed term) rather than the nominal rate
    measured_rate_includes_noise: bool = True

    @classmethod
    def from_dict(cls, d: dict | None, where: str = "uncertainty") -> "UncertaintyConfig":
        d = dict(d or {})
        known = {f.name: f for f in fields(cls)}
        unknown = set(d) - set(known)
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}")
        kw = {}
        for key, value in d.items():
            if key == "measured_rate_includes_noise":
                if not isinstance(value, bool):
                    raise ConfigError(f"{where}.{key}: must be true or false, got {value!r}")
                kw[key] = value
                continue
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise ConfigError(f"{where}.{key}: must be a number, got {value!r}") from None
            positive = key.endswith("hold_min")
            if not math.isfinite(v) or v < 0 or (positive and v == 0):
                raise ConfigError(f"{where}.{key}: must be {'> 0' if positive else '>= 0'} and finite, "
                                  f"got {value!r}")
            kw[key] = v
        cfg = cls(**kw)
        if cfg.input_delay_max_min >= SAMPLE_MINUTES:
            raise ConfigError(f"{where}.input_delay_max_min: must be < {SAMPLE_MINUTES} min")
        return cfg

    def noise_free(self) -> "UncertaintyConfig":
        return UncertaintyConfig(state_noise=0.0, slow_noise=0.0, pg0_noise=0.0,
                                 input_delay_max_min=0.0, input_uncertainty=0.0)


@dataclass(frozen=True)
class Measurement:
    """What the plant reports at the end of sample k (t in minutes since start)."""

    k: int
    t_min: float
    x: np.ndarray               # 22 states, mM
    q_glc: float                # measured glucose uptake, pmol/(cell day)
    p_g0: float                 # measured (estimated) G0 %, with measurement noise
    q_glc_nominal: float        # nominal-model uptake at x (no noise), for plots
    p_g0_true: float            # map(q_glc) without measurement noise
    mu: float                   # specific growth rate, 1/day (= bleed / V)
    u_applied: float            # input that acted at the end of the sample (after uncertainty)
    delay_min: float            # input delay drawn for this sample


class PerfusionSimulator:
    """Advance the plant one 5-min sample at a time: `step(u) -> Measurement`."""

    def __init__(self, reactor: ReactorConfig | None = None, uncertainty: UncertaintyConfig | None = None,
                 glycosylation: dict | None = None, seed: int = 0, u_initial: float = 1.0,
                 x_initial=None, model: ReactorModel | None = None, max_step_min: float = 0.5):
        self.model = model or ReactorModel(reactor)
        self.uncertainty = uncertainty or UncertaintyConfig()
        self.g0_map = glycosylation_map(glycosylation)
        if not 0 < max_step_min <= SAMPLE_MINUTES:
            raise ConfigError(f"max_step_min: must be in (0, {SAMPLE_MINUTES}], got {max_step_min}")
        self.max_step_days = max_step_min / MINUTES_PER_DAY
        self._rk4 = self.model.rk4_function(1, "plant_rk4")
        self._chains: dict[int, object] = {}      # steps per sample -> mapaccum of _rk4
        self._rates = self.model.rates_fn         # the measurement's rates (compiled by compile_step)
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self._check_u(u_initial, "u_initial")
        self.x = (np.array(x_initial, dtype=float) if x_initial is not None
                  else self.model.steady_state(u_initial))
        if self.x.shape != (N_STATES,) or not np.all(np.isfinite(self.x)):
            raise ConfigError(f"x_initial: must be {N_STATES} finite concentrations")
        self.k = 0
        self.t_min = 0.0
        self.u_prev = float(u_initial)
        self._fast = np.zeros(N_STATES)
        self._slow = np.zeros(N_STATES)
        self._next_fast = 0.0
        self._next_slow = 0.0
        self._last_draws = (0.0, 0.0)      # (delay, ν_PG0) of the last sample: measure() repeats it
        self.disturbance_scale = self.uncertainty.disturbance_scale

    @staticmethod
    def _check_u(u, name="u"):
        if isinstance(u, bool) or not isinstance(u, (int, float, np.floating)) or not math.isfinite(u):
            raise ValueError(f"{name}: must be a finite number in [0, 1], got {u!r}")
        if not 0.0 <= u <= 1.0:
            raise ValueError(f"{name}: must be in [0, 1], got {u!r}")

    def compile_step(self) -> bool:
        """Swap the RK4 step (CasADi VM) for the same Function compiled to C (perfusion_model.compiled,
        the filter's kernel cache), ~2.5x faster per step, and the measurement's rates likewise. Each
        is kept only if it returns bit-identical values at a test point (they do with cc -O1: 0
        difference over 5000 chained steps); otherwise the VM stays. Returns whether the step swapped."""
        import warnings

        from perfusion_model.compiled import compile_functions
        fn, rates = self._rk4, self._rates
        m = 1.0 + 0.3 * np.sin(np.arange(self.x.size))
        args, rate_args = [self.x.copy(), 0.8, m, 0.5 / 1440.0], [self.x.copy(), m]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            (ext, ok), (ext_rates, ok_rates) = compile_functions([(fn, args, False),
                                                                  (rates, rate_args, False)])
        if not ok or not np.array_equal(np.array(fn(*args)), np.array(ext(*args))):
            return False
        self._rk4 = ext
        self._chains = {}
        if ok_rates and all(np.array_equal(np.array(a), np.array(b))
                            for a, b in zip(rates(*rate_args), ext_rates(*rate_args))):
            self._rates = ext_rates
        return True

    def _chain(self, x, us, ms, dts) -> np.ndarray:
        """x after the RK4 steps (us[i], ms[i], dts[i]) in order, in one call: the step's mapaccum
        over that many steps (one per length, made on first use). The same step Function
        (VM or compiled) runs in the same order, so the result is bit-identical to calling it step
        by step; one call instead of ~11 saves the per-call overhead (~0.07 ms each)."""
        n = len(dts)
        if n not in self._chains:
            self._chains[n] = self._rk4.mapaccum(f"{self._rk4.name()}_x{n}", n)
        xs = self._chains[n](x, np.array(us)[None, :], np.array(ms).T, np.array(dts)[None, :])
        return np.array(xs[:, -1]).ravel()

    def set_disturbance_scale(self, scale: float) -> None:
        """Scale every uncertainty magnitude from the next sample on (the paper's 30 % cut: 0.7)."""
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale >= 0):
            raise ValueError(f"disturbance_scale: must be finite and >= 0, got {scale!r}")
        self.disturbance_scale = float(scale)

    def _multiplier(self, t_min: float) -> np.ndarray:
        """Perturbation of the reaction terms in force at t (redrawn on the hold grids)."""
        unc = self.uncertainty
        while t_min >= self._next_fast - 1e-9:
            self._fast = self.rng.uniform(-unc.state_noise, unc.state_noise, N_STATES)
            self._next_fast += unc.state_noise_hold_min
        while t_min >= self._next_slow - 1e-9:
            self._slow = self.rng.uniform(-unc.slow_noise, unc.slow_noise, N_STATES)
            self._next_slow += unc.slow_noise_hold_min
        return 1.0 + self.disturbance_scale * (self._fast + self._slow)

    def current_mismatch(self, include_fast: bool = False) -> np.ndarray:
        """The multiplicative plant-model mismatch of every state's reaction term in force now: the
        held slow component (1 + scale·ν_slow), optionally with the 0.5-min white one. For the
        oracle filter of the ceiling experiment only; a real plant does not expose it."""
        part = self._slow + (self._fast if include_fast else 0.0)
        return 1.0 + self.disturbance_scale * part

    def _breakpoints(self, t0: float, t1: float, delay: float) -> list[float]:
        unc = self.uncertainty
        pts = {t0, t1, t0 + delay}
        for hold, nxt in ((unc.state_noise_hold_min, self._next_fast),
                          (unc.slow_noise_hold_min, self._next_slow)):
            t = nxt
            while t < t1 - 1e-9:
                if t > t0 + 1e-9:
                    pts.add(t)
                t += hold
        return sorted(p for p in pts if t0 - 1e-12 <= p <= t1 + 1e-12)

    def _draws(self):
        """Everything a sample takes from the generator, in step()'s order: (delay, ν_in, ν_PG0,
        the segments [(a, b, multiplier)] of the sample). Restore replays exactly this."""
        unc, s = self.uncertainty, self.disturbance_scale
        delay = self.rng.uniform(0.0, unc.input_delay_max_min * s) if unc.input_delay_max_min else 0.0
        nu_in = self.rng.uniform(-unc.input_uncertainty, unc.input_uncertainty) * s
        nu_pg0 = self.rng.uniform(-unc.pg0_noise, unc.pg0_noise) * s
        t0, t1 = self.t_min, self.t_min + SAMPLE_MINUTES
        pts = self._breakpoints(t0, t1, delay)
        segments = [(a, b, self._multiplier(a)) for a, b in zip(pts[:-1], pts[1:]) if b - a >= 1e-12]
        return delay, nu_in, nu_pg0, segments

    def step(self, u: float) -> Measurement:
        """Apply u over the next sample (after the input delay) and measure at its end."""
        self._check_u(u)
        delay, nu_in, nu_pg0, segments = self._draws()
        u_eff = min(1.0, max(0.0, float(u) * (1.0 + nu_in)))
        t0, t1 = self.t_min, self.t_min + SAMPLE_MINUTES
        us, ms, dts = [], [], []
        for a, b, m in segments:
            u_seg = self.u_prev if a < t0 + delay - 1e-12 else u_eff
            dt_days = (b - a) / MINUTES_PER_DAY
            n = max(1, math.ceil(dt_days / self.max_step_days - 1e-9))
            us += [u_seg] * n
            ms += [m] * n
            dts += [dt_days / n] * n
        self.x = self._chain(self.x, us, ms, dts)
        if not np.all(np.isfinite(self.x)):
            raise FloatingPointError(f"plant state became non-finite at sample {self.k + 1}")
        self.k += 1
        self.t_min = t1
        self.u_prev = u_eff
        self._last_draws = (delay, nu_pg0)
        return self._measure(u_eff, delay, nu_pg0)

    def restore(self, sample: int, x, u_prev: float, scale_of=None) -> Measurement:
        """Continue from a recorded sample: replay the generator through samples 0..sample-1
        (`scale_of(j)`: the disturbance_scale step j -> j+1 was taken with; default: the current
        one), then take the recorded state x and input. Returns the measurement of `sample` as the
        uninterrupted plant made it (its P_G0 noise included): the caller compares it with the
        recorded one. Only from a fresh plant (sample 0, nothing stepped)."""
        if self.k != 0 or self.t_min != 0.0:
            raise ValueError("restore: only a fresh plant (at sample 0) can be restored")
        if isinstance(sample, bool) or not isinstance(sample, int) or sample < 0:
            raise ValueError(f"restore: sample must be an integer >= 0, got {sample!r}")
        self._check_u(u_prev, "u_prev")
        x = np.array(x, dtype=float)
        if x.shape != (N_STATES,) or not np.all(np.isfinite(x)):
            raise ValueError(f"restore: x must be {N_STATES} finite concentrations")
        final_scale = self.disturbance_scale
        for j in range(sample):
            self.disturbance_scale = final_scale if scale_of is None else float(scale_of(j))
            delay, _, nu_pg0, _ = self._draws()
            self.t_min += SAMPLE_MINUTES
            self._multiplier(self.t_min)          # _measure's draw at the sample's end
            self._last_draws = (delay, nu_pg0)
            self.k += 1
        self.disturbance_scale = final_scale if scale_of is None or sample == 0 \
            else float(scale_of(sample - 1))
        self.x, self.u_prev = x, float(u_prev)
        return self.measure()

    def _measure(self, u_eff: float, delay: float, nu_pg0: float) -> Measurement:
        m = self._multiplier(self.t_min)
        q_glc_real, mu, q = self._rates(self.x, m)
        q_nom = -WMAX_SCALE * float(q[GLC])          # the same rates, without the perturbation
        q_meas = float(q_glc_real) if self.uncertainty.measured_rate_includes_noise else q_nom
        p_true = float(self.g0_map(q_meas))
        return Measurement(k=self.k, t_min=self.t_min, x=self.x.copy(), q_glc=q_meas,
                           p_g0=p_true + nu_pg0, q_glc_nominal=q_nom, p_g0_true=p_true,
                           mu=float(mu), u_applied=u_eff, delay_min=delay)

    def measure(self) -> Measurement:
        """The measurement at the current time without advancing (sample 0 before any step; after
        a step or a restore, that sample's measurement again, its draws included)."""
        delay, nu_pg0 = self._last_draws
        return self._measure(self.u_prev, delay, nu_pg0)


STATE_INDEX = {name: i for i, name in enumerate(STATE_NAMES)}
__all__ = ["PerfusionSimulator", "UncertaintyConfig", "Measurement", "SAMPLE_MINUTES", "STATE_INDEX",
           "STATE_GLC"]
