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
and ``κ`` by maximum likelihood of ``ê ~ N(0, s² + κ v)`` (``κ`` is defined where ``v`` varies
between positions, ~13× in focus; it is kept in ``[1, 10]``, with a weak prior around 2 that
decides where ``v`` hardly varies and the data do not), and :func:`jitter_weights` gives
the posterior-mean weights ``s² / (s² + κ v)``: a dark or flat patch's jitter estimate is
shrunk, a sharp one's is kept, and where the data show no jitter above the noise (``s² → 0``)
none is applied. iCGD shrinks the restart positions' part to it at C, and under
``positions.stage2_remainder = posterior`` each stage-2 step moves the unclaimed part toward it
(:func:`jitter_map_step`: the prior as a regulariser, so it cannot random-walk with the
object's fit to the noise).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import optimize

from ._grid import as_vectors

__all__ = ["JitterPrior", "cramer_rao_A2", "jitter_map_step", "jitter_prior", "jitter_weights"]

_MIN_VARIANCE_A2 = 1e-10
"""Floor of ``s²`` (Å²): no evidence of jitter pulls the remainder back to zero."""

MAX_INFORMATION_FACTOR = 10.0
"""Largest ``κ`` the fit may choose: an estimate ten times noisier in variance than its bound
(three times in spread) is where the premise of a nearly efficient estimate ends; measured
1.7–2.6 on in-focus scans. Without a ceiling ``κ`` is not determined where ``v`` is uniform."""

_FACTOR_GRID = 25
"""Points of the log grid of ``κ`` before the 1-D refinement."""

TYPICAL_INFORMATION_FACTOR = 2.0
"""The centre of the weak prior on ``κ``: the middle of the 1.7–2.6 measured on in-focus
scans, where ``v`` varies enough between positions for the data to determine it."""

INFORMATION_FACTOR_LOG_SPREAD = float(np.log(2.0))
"""The prior's spread of ``ln κ`` (one standard deviation: ``κ`` between 1 and 4). Where ``v``
hardly varies (a defocused probe) the data determine only ``s² + κ v``, not ``κ``: without a
prior the fit then drifted to the ceiling and halved a jitter that GD had measured to within
its error (simulated 100 Å defocus, 1e6 e/Å², 16×16: 0.044 → 0.070 Å). Where ``v`` varies,
hundreds of positions outweigh it."""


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
    estimate_A: np.ndarray,
    variance_A2: np.ndarray,
    *,
    min_factor: float = 1.0,
    max_factor: float = MAX_INFORMATION_FACTOR,
) -> JitterPrior:
    """``s²`` per axis and ``κ`` from ML estimates ``ê`` (N, 2) Å and their bound ``v`` (N, 2) Å².

    The marginal model ``ê ~ N(0, s²_axis + κ v)``, ``κ`` in ``[min_factor, max_factor]`` with
    a weak log-normal prior (:data:`TYPICAL_INFORMATION_FACTOR`,
    :data:`INFORMATION_FACTOR_LOG_SPREAD`): for each ``κ`` of a log grid the two ``s²`` are
    1-D likelihood maximisations, and the most probable ``κ`` is refined between its
    neighbours. Unlike a regression of ``ê²`` on ``v`` it weights each position by its own
    variance, so it stays right where ``v`` hardly varies (a defocused probe) or is tiny
    against ``s²`` (high dose): there the regression's slope ``κ`` is free and ran to 3478 on a
    simulated 200 Å defocus scan at 1e6 e/Å², zeroing a jitter of 0.1 Å per axis that the data
    determine to 0.003 Å.
    """
    e = as_vectors(estimate_A, "estimate_A")
    v = np.asarray(variance_A2, dtype=np.float64)
    if v.shape != e.shape:
        raise ValueError(f"variance_A2 must have the shape of estimate_A {e.shape}, got {v.shape}")
    if not 1.0 <= min_factor <= max_factor:
        raise ValueError(f"need 1 ≤ min_factor ≤ max_factor, got {min_factor}, {max_factor}")
    finite = np.all(np.isfinite(v), axis=1)
    e, v = e[finite], v[finite]
    if len(e) < 3:
        return JitterPrior(np.full(2, _MIN_VARIANCE_A2), float(min_factor))
    e2 = e**2
    grid = np.geomspace(min_factor, max_factor, _FACTOR_GRID) if max_factor > min_factor else (
        np.array([min_factor]))

    def objectives(log_k: np.ndarray) -> np.ndarray:  # −2 ln of likelihood × prior of ln κ
        prior = ((log_k - np.log(TYPICAL_INFORMATION_FACTOR)) / INFORMATION_FACTOR_LOG_SPREAD) ** 2
        return _axis_variances(e2, np.exp(log_k)[:, None, None] * v[None])[1] + prior

    def objective(log_k: float) -> float:
        return float(objectives(np.array([log_k]))[0])

    best = int(np.argmin(objectives(np.log(grid))))
    if len(grid) > 1:
        lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
        refined = optimize.minimize_scalar(
            objective, bounds=(np.log(lo), np.log(hi)), method="bounded",
            options={"xatol": 1e-4})
        kappa = float(np.exp(refined.x))
    else:
        kappa = float(grid[0])
    s2, _ = _axis_variances(e2, kappa * v[None])
    return JitterPrior(s2[0], kappa)


_NEWTON_STEPS = 40
"""Most Newton iterations of the ML ``s²``; from the moment estimate they converge to 1e-9
relative in under ten."""


def _axis_variances(e2: np.ndarray, noise_A2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ML ``s²`` of ``ê ~ N(0, s² + noise)`` per axis and the negative log-likelihood there,
    for a stack of noise models at once: ``e2`` (N, 2), ``noise_A2`` (M, N, 2) → ``s²`` (M, 2)
    and the NLL (M,) summed over both axes.

    Newton's method in ``s²`` (gradient ``Σ(w − x w²)``, curvature ``Σ(2x w³ − w²)``, ``w =
    1/(s² + n)``; Fisher scoring, curvature ``Σw²``, where the curvature is not positive) from
    the moment estimate, kept in ``[floor, 4 mean(x)]``: one vectorised pass for every ``κ`` of
    the grid instead of a scalar search each, so the prior can be refitted every stage-2
    iteration."""
    x = e2[None, :, :]
    floor = _MIN_VARIANCE_A2
    top = np.maximum(np.mean(e2, axis=0) * 4.0, floor)[None, :]
    s2 = np.clip(np.mean(x - noise_A2, axis=1), floor, top)
    for _ in range(_NEWTON_STEPS):
        w = 1.0 / (s2[:, None, :] + noise_A2)
        w2 = w * w
        gradient = np.sum(w - x * w2, axis=1)
        curvature = np.sum(2.0 * x * w2 * w - w2, axis=1)
        curvature = np.where(curvature > 0, curvature, np.sum(w2, axis=1))
        updated = np.clip(s2 - gradient / curvature, floor, top)
        if np.all(np.abs(updated - s2) <= 1e-9 * s2):
            s2 = updated
            break
        s2 = updated
    var = s2[:, None, :] + noise_A2
    nll = np.sum(np.log(var) + x / var, axis=(1, 2))
    return s2, nll


def jitter_weights(prior: JitterPrior, variance_A2: np.ndarray) -> np.ndarray:
    """Empirical-Bayes weights ``s² / (s² + κ v)`` (N, 2) of each position's unclaimed shift;
    0 where ``v`` is infinite (no information)."""
    v = prior.information_factor * np.asarray(variance_A2, dtype=np.float64)
    s2 = np.asarray(prior.variance_A2, dtype=np.float64)[None, :]
    return np.where(np.isfinite(v), s2 / (s2 + np.where(np.isfinite(v), v, 0.0)), 0.0)


def jitter_map_step(current_A: np.ndarray, step_A: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The move ``w r − (1 − w) R`` (N, 2) Å of the unclaimed part ``R`` (``current_A``) that a GD
    step ``r`` (``step_A``, its unclaimed part) would have moved to ``ê = R + r``: to the
    posterior mean ``w ê`` (``weights`` from :func:`jitter_weights`). Where ``w = 1`` it is the
    GD step; where ``w = 0`` it returns ``R`` to zero; ``R + step`` is ``w (R + r)``, so
    repeated steps cannot grow ``R`` beyond what the data's estimate ``ê`` supports."""
    w = np.asarray(weights, dtype=np.float64)
    return w * np.asarray(step_A, dtype=np.float64) - (1.0 - w) * np.asarray(current_A,
                                                                              dtype=np.float64)
