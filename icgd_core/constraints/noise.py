"""Noise-aware estimate of the part of the shifts that no constraint claims (the scan jitter).

At finite dose each position's own estimate is noisy: the Cramér–Rao bound of one position
along one axis is ``v = pixel² / (2 Σ|g|²)`` for Poisson counts (``Σ|g|²`` the EQ5 denominator in
counts per object pixel², the amplitude noise ``1/4`` count, and about half of ``Σ|g|²`` the
part of the gradient that changes ``|Ψ|``; on simulated MoS2 at 9000 electrons per position
this gives 0.064 Å against 0.066 Å from the true object and probe). The affine, line and LPF
classes pool hundreds of positions and are nearly noise-free; what is left, ``e``, is estimated
from one position alone, and plain GD converges to that noisy estimate (0.103 Å there).

The model: the true ``e`` is normal with variance ``s²`` per axis, the converged estimate is
``e`` plus noise of variance ``κ v`` (``κ ≥ 1``: the object is fitted to the same noise, so the
joint estimate is worse than the bound; measured 2.6). :func:`jitter_prior` estimates ``s²``
and ``κ`` from the estimates by the moment regression ``ê² = s² + κ v`` (``v`` varies ~13×
between positions, so both are defined), and :func:`jitter_weights` gives the posterior-mean
weights ``s² / (s² + κ v)``: a dark or flat patch's jitter estimate is shrunk, a sharp one's is
kept, and where the data show no jitter above the noise (``s² → 0``) none is applied.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._grid import as_vectors

__all__ = ["JitterPrior", "cramer_rao_A2", "jitter_prior", "jitter_weights"]

_MIN_VARIANCE_A2 = 1e-10
"""Floor of ``s²`` (Å²): no evidence of jitter pulls the remainder back to zero."""


class JitterPrior(NamedTuple):
    """Result of :func:`jitter_prior`."""

    variance_A2: np.ndarray
    """(2,) float64 ``s²`` per axis (y, x), Å²: the spread of the jitter the data support."""
    information_factor: float
    """``κ``: each position's estimate has ``κ ×`` the Cramér–Rao variance."""


def cramer_rao_A2(denominator: np.ndarray, pixel_size_A: float) -> np.ndarray:
    """Per-position, per-axis variance ``pixel² / (2 Σ|g|²)`` (Å²) for Poisson counts.

    ``denominator``: (N, 2) EQ5 denominators ``Σ|g|²`` in counts per object pixel²; a zero
    denominator (no information) gives an infinite variance.
    """
    den = np.asarray(denominator, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return np.where(den > 0, float(pixel_size_A) ** 2 / (2.0 * np.maximum(den, 1e-300)),
                        np.inf)


def jitter_prior(
    estimate_A: np.ndarray, variance_A2: np.ndarray, *, min_factor: float = 1.0
) -> JitterPrior:
    """``s²`` per axis and ``κ`` from ML estimates ``ê`` (N, 2) Å and their bound ``v`` (N, 2) Å².

    Least squares of ``ê² = s²_axis + κ v`` over both axes; ``κ`` is kept ≥ ``min_factor`` and
    ``s²`` then re-estimated as ``mean(ê² − κ v)``, floored at 1e-10 Å².
    """
    e = as_vectors(estimate_A, "estimate_A")
    v = np.asarray(variance_A2, dtype=np.float64)
    if v.shape != e.shape:
        raise ValueError(f"variance_A2 must have the shape of estimate_A {e.shape}, got {v.shape}")
    finite = np.all(np.isfinite(v), axis=1)
    e, v = e[finite], v[finite]
    if len(e) < 3:
        return JitterPrior(np.full(2, _MIN_VARIANCE_A2), float(min_factor))
    n = len(e)
    design = np.zeros((2 * n, 3))
    design[:n, 0] = 1.0
    design[n:, 1] = 1.0
    design[:, 2] = np.concatenate([v[:, 0], v[:, 1]])
    target = np.concatenate([e[:, 0], e[:, 1]]) ** 2
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    kappa = max(float(coef[2]), float(min_factor)) if np.isfinite(coef[2]) else float(min_factor)
    s2 = np.maximum(np.mean(e**2 - kappa * v, axis=0), _MIN_VARIANCE_A2)
    return JitterPrior(s2, kappa)


def jitter_weights(prior: JitterPrior, variance_A2: np.ndarray) -> np.ndarray:
    """Empirical-Bayes weights ``s² / (s² + κ v)`` (N, 2) of each position's unclaimed shift;
    0 where ``v`` is infinite (no information)."""
    v = prior.information_factor * np.asarray(variance_A2, dtype=np.float64)
    s2 = np.asarray(prior.variance_A2, dtype=np.float64)[None, :]
    return np.where(np.isfinite(v), s2 / (s2 + np.where(np.isfinite(v), v, 0.0)), 0.0)
