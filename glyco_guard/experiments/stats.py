"""Confidence intervals for paired cost comparisons: block bootstrap over whole-hour blocks.

The violation cost is autocorrelated (the `paper` mismatch is held 60 min, the plant's slow modes are
hours), so an iid bootstrap or a t interval of the per-sample differences would be far too narrow.
The paired run (filter and feedback only on the same seed and realisation) is cut into
non-overlapping blocks of `block` samples (12 = 1 h); blocks are resampled with replacement, the pair
(filter, feedback-only) of a block always together, and every statistic is recomputed per resample;
the interval is the 2.5-97.5 % percentile. Correlation longer than a block is not captured, so the
interval is a lower bound on the uncertainty when the cost has day-long modes; `block` can be raised.
Pooled over seeds (`pooled_reduction`): a two-stage bootstrap, seeds resampled with replacement, then
blocks within each drawn seed; the pooled reduction is 1 − Σ filter / Σ feedback only over the seeds'
samples (each seed weighted by its samples).
"""
from __future__ import annotations

import numpy as np

BLOCK = 12          # samples per block: one hour of 5-min samples
N_BOOT = 2000


def _blocks(a, block: int) -> np.ndarray:
    a = np.asarray(a, float)
    nb = a.size // block
    if nb < 2:
        raise ValueError(f"need at least 2 blocks of {block} samples, got {a.size} samples")
    return a[: nb * block].reshape(nb, block).mean(axis=1)


def _ci(values) -> list[float]:
    return [float(np.percentile(values, 2.5)), float(np.percentile(values, 97.5))]


def paired_reduction(cost_filter, cost_feedback, block: int = BLOCK, n_boot: int = N_BOOT,
                     seed: int = 0) -> dict:
    """Mean costs, their paired difference and the reduction (%) with 95 % block-bootstrap CIs.

    Samples beyond the last whole block are left out of the CIs and of the means reported here."""
    f = _blocks(cost_filter, block)
    b = _blocks(cost_feedback, block)
    if f.size != b.size:
        raise ValueError("paired series must have the same length")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, f.size, size=(n_boot, f.size))
    mf, mb = f[idx].mean(axis=1), b[idx].mean(axis=1)
    red = 100.0 * (1.0 - mf / mb)
    return {"samples": int(f.size * block), "block_samples": block, "n_boot": n_boot,
            "cost_filter": float(f.mean()), "cost_filter_ci95": _ci(mf),
            "cost_feedback_only": float(b.mean()), "cost_feedback_only_ci95": _ci(mb),
            "difference": float(b.mean() - f.mean()), "difference_ci95": _ci(mb - mf),
            "reduction_pct": float(100.0 * (1.0 - f.mean() / b.mean())), "reduction_pct_ci95": _ci(red)}


def pooled_reduction(pairs, block: int = BLOCK, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """pairs: [(cost_filter, cost_feedback)] per seed. Pooled reduction with a two-stage bootstrap."""
    fb = [(_blocks(f, block), _blocks(b, block)) for f, b in pairs]
    if not fb:
        raise ValueError("no seeds")
    tot_f = sum(f.sum() for f, _ in fb)
    tot_b = sum(b.sum() for _, b in fb)
    rng = np.random.default_rng(seed)
    reds = np.empty(n_boot)
    for r in range(n_boot):
        sf = sb = 0.0
        for s in rng.integers(0, len(fb), size=len(fb)):
            f, b = fb[s]
            i = rng.integers(0, f.size, size=f.size)
            sf, sb = sf + f[i].sum(), sb + b[i].sum()
        reds[r] = 100.0 * (1.0 - sf / sb)
    return {"seeds": len(fb), "block_samples": block, "n_boot": n_boot,
            "cost_filter": float(tot_f / sum(f.size for f, _ in fb)),
            "cost_feedback_only": float(tot_b / sum(b.size for _, b in fb)),
            "reduction_pct": float(100.0 * (1.0 - tot_f / tot_b)), "reduction_pct_ci95": _ci(reds)}


def pooled_ratio(triples, block: int = BLOCK, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """triples: [(cost_filter, cost_ceiling, cost_feedback)] per seed, paired sample by sample.
    Pooled reduction of the filter, of the ceiling and their ratio, each with a 95 % CI from the
    same two-stage resamples (seeds, then whole-hour blocks)."""
    bl = [tuple(_blocks(a, block) for a in t) for t in triples]
    if not bl:
        raise ValueError("no seeds")
    def red(sf, sc, sb):
        return 100.0 * (1.0 - sf / sb), 100.0 * (1.0 - sc / sb)
    rf, rc = red(*(sum(t[i].sum() for t in bl) for i in range(3)))
    rng = np.random.default_rng(seed)
    bf, bc, br = np.empty(n_boot), np.empty(n_boot), np.empty(n_boot)
    for r in range(n_boot):
        acc = np.zeros(3)
        for s in rng.integers(0, len(bl), size=len(bl)):
            i = rng.integers(0, bl[s][0].size, size=bl[s][0].size)
            acc += [bl[s][0][i].sum(), bl[s][1][i].sum(), bl[s][2][i].sum()]
        bf[r], bc[r] = red(*acc)
        br[r] = bf[r] / bc[r] if bc[r] else np.nan
    return {"seeds": len(bl), "block_samples": block, "n_boot": n_boot,
            "reduction_pct": float(rf), "reduction_pct_ci95": _ci(bf),
            "ceiling_reduction_pct": float(rc), "ceiling_reduction_pct_ci95": _ci(bc),
            "ratio_to_ceiling": float(rf / rc) if rc else None,
            "ratio_to_ceiling_ci95": _ci(br[np.isfinite(br)]) if np.isfinite(br).any() else None}
