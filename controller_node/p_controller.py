"""The paper's P law for P_G0, with the optional explorative term of a learning-based controller.

u = sat_[0,1]( (1 + nu_u) u0 + k (P_G0,opt - P_G0) ),  nu_u ~ U(-e, e) redrawn every
`exploration_hold_samples` samples (paper: e = 0.05, every sample).

The paper writes k = 0.3 "x 100 %" without the unit of the error. Measured on our plant from the u = 1
steady state (noise-free, band +-0.5 points): error as a fraction (0.003 per point) needs 285 min;
error in points (0.3 per point) needs 15 min but saturates the input on 38 % of samples under the
paper's noise. Neither matches "within 50 min", so the gain is explicit in config as
`gain_per_point` (du per percentage point) and defaults to 0.08, which reaches the band in 50 min
with no cycle and no saturation (docs/paper_deviations.md).
The controller knows nothing about constraints: that is the filter's job.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from glyco_ros.param_table import CORE, Param, check
from perfusion_model.operating_point import P_G0_OPT, U_NOMINAL

# each field's type and range, written once: from_dict checks them, the node declares them
# (controller_node/params.py), the config check reads them; defaults: the dataclass's (CORE)
FIELDS = {
    "u0": Param("float", CORE, 0.0, 1.0, description="baseline input"),
    "p_g0_opt": Param("float", CORE, 0.0, 100.0, description="P_G0 set point, %"),
    "gain_per_point": Param("float", CORE, -10.0, 10.0, description="du per percentage point of P_G0 error"),
    "exploration": Param("float", CORE, 0.0, 0.99, description="relative explorative noise on u0"),
    "exploration_hold_samples": Param("int", CORE, 1, 100000, description="samples each exploration draw is held"),
}


@dataclass(frozen=True)
class PControllerConfig:
    u0: float = U_NOMINAL
    p_g0_opt: float = P_G0_OPT
    gain_per_point: float = 0.08      # du per percentage point of P_G0 error
    exploration: float = 0.05         # e: relative explorative noise on u0, the paper's (as the YAML)
    exploration_hold_samples: int = 1

    @classmethod
    def from_dict(cls, d: dict | None, where: str = "controller") -> "PControllerConfig":
        """Validated against FIELDS (the node declares the same entries): one range per field."""
        d = dict(d or {})
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {sorted(unknown)}")
        return cls(**{k: check(FIELDS[k], v, f"{where}.{k}", ros_typed=False) for k, v in d.items()})


class PController:
    """Stateless P law plus a seeded exploration sequence (independent of the plant's noise)."""

    def __init__(self, config: PControllerConfig | None = None, seed: int = 0):
        self.config = config or PControllerConfig()
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC0DE]))
        self._nu = 0.0
        self._count = 0

    def _exploration(self) -> float:
        cfg = self.config
        if self._count % cfg.exploration_hold_samples == 0:
            self._nu = self.rng.uniform(-cfg.exploration, cfg.exploration) if cfg.exploration else 0.0
        self._count += 1
        return self._nu

    def skip(self, samples: int) -> None:
        """Advance the exploration sequence as `samples` computes would (a resumed run: the
        controller restarted at that sample draws what the uninterrupted one drew there)."""
        for _ in range(int(samples)):
            self._exploration()

    def compute(self, p_g0: float) -> float:
        """u_desired for the measured P_G0 (%); a non-finite measurement holds u0 (no error term)."""
        cfg = self.config
        nu = self._exploration()
        error = cfg.p_g0_opt - p_g0 if math.isfinite(p_g0) else 0.0
        u = (1.0 + nu) * cfg.u0 + cfg.gain_per_point * error
        return min(1.0, max(0.0, u))
