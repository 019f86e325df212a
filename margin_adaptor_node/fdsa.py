"""Finite-difference stochastic approximation (FDSA) of the constraint margin θ, one window mean at a time.

The learner never sees samples: the adaptor averages n_eval cost samples taken while an evaluation point
is in force and hands the mean over with `tell_mean`. That keeps the learner a small, serialisable state
machine (j, θ_j, the evaluation points of iteration j and the means collected so far).

Deviations from the paper's printed text (recorded in docs/paper_deviations.md):
- descent: θ_{j+1} = Π(θ_j − a_j·DJ). The paper prints "+", which would climb the cost.
- the evaluation points θ_j ± c_j are projected onto [θ_min, θ_max] too, and the finite difference uses the
  actual distance between the two projected points (θ_0 = 0 = θ_min gives points c_j and 0, so the
  denominator is c_j, not 2c_j). This keeps DJ an unbiased slope of the chord that was really measured.
- boundary handling (issue #14; measured in docs/paper_deviations.md): with "project" (the paper's Π) a
  descent step that leaves [θ_min, θ_max] is cut to the bound, and from θ_0 = θ_min a step cut to 0 was
  taken for convergence. "cut_not_small" keeps Π but never counts a step the projection shortened as
  small (convergence needs an unprojected |a_j·DJ| < ρ); "reflect" mirrors the step at the bound
  (θ_min + (θ_min − raw)), so the learner leaves the bound and the test runs on the real step.
  `interior_start` lifts the episode's start to at least θ_min + c_1 (the first pair is then
  symmetric: θ_min + 2c_1 and θ_min).
- SPSA (one simultaneous ±1 perturbation for all components) is optional; its perturbation of iteration j
  is drawn from a generator seeded by (spsa_seed, episode, j), so a resumed learner draws the same one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRADIENTS = ("fdsa", "spsa")
BOUNDARIES = ("project", "cut_not_small", "reflect")


@dataclass(frozen=True)
class FdsaConfig:
    a: float = 1.2e-3            # a_j = a / (j + A)^alpha
    A: float = 3.0
    alpha: float = 0.906
    c: float = 0.016             # c_j = c / j^gamma
    gamma: float = 0.4
    n_eval: int = 48             # cost samples averaged per evaluation point
    rho_learning: float = 1e-3   # converged when max_l |θ_{j+1} − θ_j| < rho_learning ...
    consecutive: int = 1         # ... for this many consecutive iterations (1 = paper)
    max_iterations: int = 30     # per learning episode; the episode then ends unconverged
    theta0: float | tuple = 0.0  # scalar, or a tuple for a vector margin
    theta_min: float | tuple = 0.0
    theta_max: float | tuple = 0.2
    gradient: str = "fdsa"       # "fdsa": a ± pair per component; "spsa": one ± pair in total
    spsa_seed: int = 0
    boundary: str = "project"    # one of BOUNDARIES ("project" = the paper)
    interior_start: bool = False # start each episode at >= θ_min + c_1 (and <= θ_max − c_1)

    @property
    def dim(self) -> int:
        return int(np.size(self.theta0))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        shape = (self.dim,)
        return (np.broadcast_to(np.asarray(self.theta_min, float), shape).copy(),
                np.broadcast_to(np.asarray(self.theta_max, float), shape).copy())


def gains(j: int, cfg: FdsaConfig) -> tuple[float, float]:
    """(a_j, c_j) for iteration j >= 1."""
    return cfg.a / (j + cfg.A) ** cfg.alpha, cfg.c / j ** cfg.gamma


class FdsaLearner:
    """One learning episode from a start margin; call `tell_mean` once per evaluated point."""

    def __init__(self, cfg: FdsaConfig, theta_start, episode: int = 0):
        self.cfg = cfg
        self.episode = episode
        self.lo, self.hi = cfg.bounds()
        self.theta = self.project(theta_start)
        if cfg.interior_start:
            _, c1 = gains(1, cfg)
            self.theta = np.clip(self.theta, np.minimum(self.lo + c1, (self.lo + self.hi) / 2),
                                 np.maximum(self.hi - c1, (self.lo + self.hi) / 2))
        self.j = 1
        self.small_steps = 0
        self.converged = False
        self.exhausted = False
        self.points: list[np.ndarray] = []
        self.values: list[float] = []
        self._begin_iteration()

    def project(self, theta) -> np.ndarray:
        return np.clip(np.asarray(theta, float).reshape(self.cfg.dim), self.lo, self.hi)

    @property
    def done(self) -> bool:
        return self.converged or self.exhausted

    @property
    def current_point(self) -> np.ndarray:
        return self.points[len(self.values)]

    def _begin_iteration(self) -> None:
        _, c_j = gains(self.j, self.cfg)
        if self.cfg.gradient == "spsa":
            rng = np.random.default_rng([self.cfg.spsa_seed, self.episode, self.j])
            directions = [rng.choice([-1.0, 1.0], size=self.cfg.dim)]
        else:
            directions = list(np.eye(self.cfg.dim))
        self.points = [self.project(self.theta + s * c_j * d) for d in directions for s in (1.0, -1.0)]
        self.values = []

    def _gradient(self) -> np.ndarray:
        plus, minus = self.points[0::2], self.points[1::2]
        dj_plus, dj_minus = np.array(self.values[0::2]), np.array(self.values[1::2])
        if self.cfg.gradient == "spsa":
            return (dj_plus[0] - dj_minus[0]) / (plus[0] - minus[0])
        width = np.array([p[l] - m[l] for l, (p, m) in enumerate(zip(plus, minus))])
        return (dj_plus - dj_minus) / width

    def tell_mean(self, mean_cost: float) -> dict | None:
        """Record J at the current point; returns the iteration record when the iteration completes."""
        if self.done:
            raise RuntimeError("learning episode already finished")
        self.values.append(float(mean_cost))
        if len(self.values) < len(self.points):
            return None
        a_j, c_j = gains(self.j, self.cfg)
        dj = self._gradient()
        raw = self.theta - a_j * dj
        if self.cfg.boundary == "reflect":
            raw = np.where(raw < self.lo, 2 * self.lo - raw, raw)
            raw = np.where(raw > self.hi, 2 * self.hi - raw, raw)
        theta_next = self.project(raw)
        step = float(np.max(np.abs(theta_next - self.theta)))
        cut = bool(np.any(np.abs(theta_next - raw) > 1e-15))
        small = step < self.cfg.rho_learning
        if self.cfg.boundary == "cut_not_small" and cut:
            small = float(np.max(np.abs(raw - self.theta))) < self.cfg.rho_learning
        self.small_steps = self.small_steps + 1 if small else 0
        self.converged = self.small_steps >= self.cfg.consecutive
        self.exhausted = not self.converged and self.j >= self.cfg.max_iterations
        record = {
            "episode": self.episode, "j": self.j, "theta": self.theta.tolist(), "c_j": c_j, "a_j": a_j,
            "points": [p.tolist() for p in self.points], "J": list(self.values),
            "J_plus": self.values[0::2], "J_minus": self.values[1::2], "DJ": dj.tolist(),
            "theta_next": theta_next.tolist(), "step": step, "cut_by_projection": cut,
            "converged": self.converged, "exhausted": self.exhausted,
        }
        self.theta = theta_next
        if not self.done:
            self.j += 1
            self._begin_iteration()
        return record

    def to_dict(self) -> dict:
        return {"episode": self.episode, "theta": self.theta.tolist(), "j": self.j,
                "small_steps": self.small_steps, "converged": self.converged,
                "exhausted": self.exhausted, "points": [p.tolist() for p in self.points],
                "values": list(self.values)}

    @classmethod
    def from_dict(cls, cfg: FdsaConfig, d: dict) -> "FdsaLearner":
        learner = cls.__new__(cls)
        learner.cfg = cfg
        learner.lo, learner.hi = cfg.bounds()
        learner.episode = int(d["episode"])
        learner.theta = np.asarray(d["theta"], float).reshape(cfg.dim)
        learner.j = int(d["j"])
        learner.small_steps = int(d["small_steps"])
        learner.converged = bool(d["converged"])
        learner.exhausted = bool(d["exhausted"])
        learner.points = [np.asarray(p, float).reshape(cfg.dim) for p in d["points"]]
        learner.values = [float(v) for v in d["values"]]
        if len(learner.values) > len(learner.points):
            raise ValueError("more evaluated values than evaluation points")
        return learner
