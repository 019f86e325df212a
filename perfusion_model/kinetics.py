"""Macro-reaction kinetics of the Hagrot 2019 model, written once for NumPy and CasADi.

w_l(c) = wmax_l * prod_j h(c_j; Ka_lj, ki_lj),  h = [c/(c+Ka) if Ka > 0 else 1] / (1 + ki*c),
q = Amac @ w.  The same code runs on a NumPy array (tests, steady states) and on a CasADi symbol
(the simulator's integrator and the filter's prediction model), so plant and nominal model cannot
drift apart by accident.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .model_data import ModelData, N_METABOLITES


class Kinetics:
    """Specific rates q(c) (mmol per mmol biomass per day) for the 23 extracellular species.

    `guard_eps` > 0 gives every (reaction, substrate) pair that consumes the substrate without a
    saturation term a Monod factor c/(c + eps): without it the unmodified data consume glucose (and
    Asp, Glu, ...) at rates that do not vanish as the substrate does, and the states run negative
    near exhaustion (docs/paper_deviations.md). 0 disables the guard.
    """

    def __init__(self, data: ModelData, guard_eps: float = 0.01):
        if not np.isfinite(guard_eps) or guard_eps < 0:
            raise ValueError(f"guard_eps: must be finite and >= 0, got {guard_eps}")
        self.data = data
        self.guard_eps = float(guard_eps)
        ka = data.ka.copy()
        if guard_eps > 0:
            ka[(data.amac.T < 0) & (data.ka == 0)] = guard_eps
        self.ka_effective = ka
        self.n_guarded = int(np.sum(ka != data.ka))
        # per metabolite: only the reactions it acts on (sparse product, also for the symbolic graph)
        self._terms = []
        for j in range(N_METABOLITES):
            rows = np.flatnonzero((ka[:, j] > 0) | (data.ki[:, j] > 0))
            if rows.size:
                self._terms.append((j, rows, ka[rows, j], data.ki[rows, j]))

    def reaction_rates(self, c):
        """w (132) for concentrations c (23, mM); c may be a NumPy array or a CasADi column."""
        symbolic = isinstance(c, (ca.SX, ca.MX))
        factors = [[] for _ in range(self.data.wmax.size)]
        for j, rows, ka, ki in self._terms:
            cj = c[j]
            for row, a, b in zip(rows, ka, ki):
                f = cj / (cj + a) if a > 0 else 1.0
                factors[row].append(f / (1.0 + b * cj) if b > 0 else f)
        w = []
        for wmax, fs in zip(self.data.wmax, factors):
            term = wmax
            for f in fs:
                term = term * f
            w.append(term)
        return ca.vertcat(*w) if symbolic else np.array(w, dtype=float)

    def specific_rates(self, c):
        """q = Amac @ w(c), 23 species, per mmol biomass per day."""
        w = self.reaction_rates(c)
        if isinstance(w, (ca.SX, ca.MX)):
            return ca.mtimes(ca.DM(self.data.amac), w)
        return self.data.amac @ w
