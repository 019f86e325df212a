"""Static glycosylation map P_G0(q_glc), chosen by name in config so it can be replaced.

The paper uses GReBA (Zhang et al. 2020/2021), whose constants are unpublished. The default is the
documented one-constant reconstruction with the paper's structure: the galactosylated fraction of
non-high-mannose glycans is Michaelis-Menten in q_glc, Gamma(q) = Gamma_max q / (K + q), and
P_G0 = 100 (1 - Gamma(q)); K is calibrated so that P_G0(q_ref) = p_ref (1.67 -> 35 %).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .reactor import ConfigError
from .operating_point import P_G0_OPT, Q_GLC_REF


@dataclass(frozen=True)
class MichaelisMentenG0:
    """P_G0(q) = 100 (1 - Gamma_max q / (K + q)) with K fixed by one calibration point."""

    q_ref: float = Q_GLC_REF     # pmol/(cell day)
    p_ref: float = P_G0_OPT      # % at q_ref
    gamma_max: float = 1.0

    def __post_init__(self):
        for name in ("q_ref", "p_ref", "gamma_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"glycosylation.{name}: must be a finite number > 0, got {v!r}")
        if not (1 - self.p_ref / 100) < self.gamma_max:
            raise ConfigError("glycosylation.gamma_max: must exceed 1 - p_ref/100 to reach p_ref")

    @property
    def k_gamma(self) -> float:
        return self.q_ref * (self.gamma_max / (1 - self.p_ref / 100) - 1)

    def __call__(self, q_glc):
        """P_G0 in % for q_glc in pmol/(cell day); works on floats, arrays and CasADi symbols."""
        return 100.0 * (1 - self.gamma_max * q_glc / (self.k_gamma + q_glc))

    def slope(self, q_glc: float) -> float:
        """dP_G0/dq_glc, % per pmol/(cell day)."""
        return -100.0 * self.gamma_max * self.k_gamma / (self.k_gamma + q_glc) ** 2


GLYCOSYLATION_MAPS = {"michaelis_menten": MichaelisMentenG0}


def glycosylation_map(config: dict | None):
    """Build the map named by `config['model']` with the remaining keys as its constants."""
    cfg = dict(config or {})
    name = cfg.pop("model", "michaelis_menten")
    if name not in GLYCOSYLATION_MAPS:
        raise ConfigError(f"glycosylation.model: unknown {name!r}; known: {sorted(GLYCOSYLATION_MAPS)}")
    try:
        return GLYCOSYLATION_MAPS[name](**cfg)
    except TypeError as exc:
        raise ConfigError(f"glycosylation: {exc}") from None
