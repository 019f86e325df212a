"""Per-sample violation cost L̄_k = λ·max(0, g_e) + P_k (paper eq. for L̄_k), fed to the adaptor.

g_e = q_glc − q_glc_ref is the high-cost soft constraint; P_k prices operating away from P_G0,opt.
The paper prints P_k = max(0, P_G0,opt − P_G0). That term is positive on the *same* side as the
violation term (P_G0 below 35 % is exactly where q_glc exceeds its reference), so both terms fall
monotonically as θ grows and the most conservative margin would be optimal — contradicting the
interior optimum θ* = 0.026 and the U-shaped cost of its Fig. 5. The reading consistent with all its
numbers is the symmetric P_k = |P_G0 − P_G0,opt| (the default). The one-sided penalty on the
conservative side, max(0, P_G0 − P_G0,opt), and the printed form stay selectable for comparison.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perfusion_model.operating_point import P_G0_OPT, Q_GLC_REF

PENALTIES = ("symmetric", "one_sided_above", "printed")


@dataclass(frozen=True)
class CostConfig:
    lam: float = 10.0           # λ, cost per unit of q_glc above its reference
    q_glc_ref: float = Q_GLC_REF     # pmol/(cell·day), corresponds to P_G0,opt without uncertainty
    p_g0_opt: float = P_G0_OPT      # %, optimal G0 glycoform percentage
    penalty: str = "symmetric"  # one of PENALTIES


def operating_penalty(p_g0, p_g0_opt: float = P_G0_OPT, penalty: str = "symmetric"):
    """P_k, the cost of operating away from P_G0,opt (in percentage points)."""
    dev = np.asarray(p_g0, dtype=float) - p_g0_opt
    if penalty == "symmetric":
        out = np.abs(dev)
    elif penalty == "one_sided_above":
        out = np.maximum(0.0, dev)
    elif penalty == "printed":
        out = np.maximum(0.0, -dev)
    else:
        raise ValueError(f"penalty: must be one of {PENALTIES}, got {penalty!r}")
    return out if out.ndim else float(out)


def violation_cost(q_glc, p_g0, config: CostConfig = CostConfig()):
    """L̄_k for one sample (floats) or many (arrays)."""
    g_e = np.asarray(q_glc, dtype=float) - config.q_glc_ref
    out = config.lam * np.maximum(0.0, g_e) + operating_penalty(p_g0, config.p_g0_opt, config.penalty)
    out = np.asarray(out)
    return out if out.ndim else float(out)
