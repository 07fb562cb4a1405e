"""The Jacobian (SVD) calibration: the CoM is a gradient field in true specimen coordinates.

Derivation, in this project's ``(y, x)`` order (index 1 = y, 2 = x). Let ``u`` be the nominal
scan coordinates in scan steps (``u = (iy, ix)``), ``r = A u`` the true specimen position
(column vectors, ``A`` in Å per step) and ``c(u) = κ ∇_r Φ(A u)`` the CoM, ``Φ`` the
probe-smoothed object phase. Then ``J_ij = ∂c_i/∂u_j = κ Σ_k H_ik A_kj``, i.e. ``J = H A``
with ``H`` the symmetric Hessian of ``Φ``, so ``J B`` with ``B = A⁻¹`` is symmetric at every
scan point: ``(J B)_12 = (J B)_21``, i.e. ``J11 b12 + J12 b22 = J21 b11 + J22 b21``, one
homogeneous linear equation per point::

    [−J21, J11, −J22, J12] · (b11, b12, b21, b22) = 0.

Stacked over the scan points, ``vec(B)`` is the right singular vector of the smallest
singular value (total least squares). Rows are not normalised, so each point weighs with
``|J|`` (points near atom columns, where the curvature is large, dominate; flat vacuum adds
nothing), times the Hann window below. ``B`` is fixed up to a real factor (scale and the
180° sign), which :func:`icgd_core.calibration.calibrate` fixes. The smallest over the second
smallest singular value measures how well the data pin ``B`` down (0 for exact data).

``J`` comes from spectral derivatives of the Hann-windowed maps, ``W ∂c = ∂(W c) − c ∂W``
(``W c`` is periodic and smooth, ``∂W`` is known exactly), so the derivative is exact for the
band-limited CoM of a sampled probe. Finite differences are not good enough: the CoM of an
atomic lattice varies on the scale of the scan step, and on simulated MoS2 (0.3 Å steps)
central differences of order 2 / 4 / 6 biased the rotation by ~1–2° / 0.4° / 0.1°, the
spectral form by < 0.01°.

Scan noise (jitter) and flags/skips make the CoM at a point that of a displaced position:
the derivatives there are wrong, often wildly (a 0.1 Å jitter at 0.3 Å steps is a third of a
step). Two defences, both on by default: the maps are smoothed by a Gaussian of
``smoothing_steps`` scan steps, which keeps the gradient structure exactly (a convolution
in ``u`` is one in ``r`` and commutes with ``∇``); and the fit is iteratively reweighted
with Tukey's biweight on the row residuals (scale from their median absolute deviation),
so the rows next to a flagged row stop counting. On simulated MoS2 with flags and skips of
0.25–0.5 Å this took the rotation error from 2.7° to 0.04°; 0.1 Å jitter on a 32 × 32 scan
still leaves ~0.5–1°, the noise of the data itself.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.ndimage

from icgd_core.calibration._window import hann_window, hann_window_gradient
from icgd_core.fft import fft2, fftfreq, ifft2

__all__ = [
    "InverseAffineFit",
    "com_jacobian",
    "fit_inverse_affine",
    "jacobian_rows",
    "null_vector",
    "robust_null_vector",
    "robust_null_vectors",
    "symmetry_rows",
    "tukey_weights",
]


class InverseAffineFit(NamedTuple):
    """A homogeneous fit of ``B = A⁻¹`` (index units), up to a real factor.

    ``inverse``: 2×2 with unit Frobenius norm; ``singular_values``: all four, descending;
    ``n_equations``: rows used.
    """

    inverse: np.ndarray
    singular_values: np.ndarray
    n_equations: int

    @property
    def residual_ratio(self) -> float:
        """Smallest over second-smallest singular value (0 = exactly determined)."""
        return float(self.singular_values[3] / self.singular_values[2])


def _spectral_gradient(field: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(∂f/∂iy, ∂f/∂ix)`` of a periodic ``(Ny, Nx, ...)`` field (Nyquist term dropped)."""
    ny, nx = field.shape[:2]
    ky = 2j * np.pi * fftfreq(ny)
    kx = 2j * np.pi * fftfreq(nx)
    if ny % 2 == 0:
        ky[ny // 2] = 0.0
    if nx % 2 == 0:
        kx[nx // 2] = 0.0
    extra = (1,) * (field.ndim - 2)
    spectrum = fft2(field, axes=(0, 1))
    d_dy = ifft2(spectrum * ky.reshape(-1, 1, *extra), axes=(0, 1)).real
    d_dx = ifft2(spectrum * kx.reshape(1, -1, *extra), axes=(0, 1)).real
    return d_dy, d_dx


def com_jacobian(com: np.ndarray, *, smoothing_steps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``J[..., i, j] = ∂c_i/∂u_j`` (1/Å per scan step) and the Hann weights, per scan point.

    ``com``: ``(Ny, Nx, 2)`` CoM maps (any field of 2-vectors on the scan grid);
    ``smoothing_steps``: Gaussian σ in scan steps applied first (0 = none). Returns
    ``J (Ny, Nx, 2, 2)`` and ``weight (Ny, Nx)``; near the edges ``J`` is less accurate and
    ``weight`` small, so use ``weight · J`` in fits.
    """
    c = np.asarray(com, dtype=np.float64)
    if c.ndim != 3 or c.shape[2] != 2:
        raise ValueError(f"com: expected (Ny, Nx, 2), got shape {c.shape}")
    ny, nx = c.shape[:2]
    if min(ny, nx) < 5:
        raise ValueError(f"com: scan {(ny, nx)} too small; need at least 5 points per axis")
    if not np.all(np.isfinite(c)):
        raise ValueError("com: NaN or Inf in the CoM maps")
    if not smoothing_steps >= 0:
        raise ValueError(f"smoothing_steps: must be ≥ 0, got {smoothing_steps}")
    if smoothing_steps > 0:
        c = scipy.ndimage.gaussian_filter(c, (smoothing_steps, smoothing_steps, 0), mode="reflect")
    w = hann_window(ny, nx)
    dw_dy, dw_dx = hann_window_gradient(ny, nx)
    c = c - np.sum(w[..., None] * c, axis=(0, 1)) / np.sum(w)
    d_dy, d_dx = _spectral_gradient(w[..., None] * c)
    jac = np.stack([d_dy - dw_dy[..., None] * c, d_dx - dw_dx[..., None] * c], axis=-1)
    return jac / w[..., None, None], w


def symmetry_rows(jacobian: np.ndarray) -> np.ndarray:
    """Rows ``[−J21, J11, −J22, J12]`` (one per point) of the equations for ``vec(B)``."""
    j = np.asarray(jacobian, dtype=np.float64).reshape(-1, 2, 2)
    return np.stack([-j[:, 1, 0], j[:, 0, 0], -j[:, 1, 1], j[:, 0, 1]], axis=1)


def null_vector(rows: np.ndarray) -> InverseAffineFit:
    """The unit ``B`` (2×2) minimising ``|rows · vec(B)|``, by SVD."""
    a = np.asarray(rows, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 4 or a.shape[0] < 3:
        raise ValueError(f"rows: expected (M ≥ 3, 4), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("rows: non-finite entries (NaN or Inf in the CoM maps)")
    _, s, vt = np.linalg.svd(a, full_matrices=False)
    if not s[0] > 0:
        raise ValueError("rows: all zero; the CoM maps carry no structure to calibrate against")
    return InverseAffineFit(vt[3].reshape(2, 2), s, a.shape[0])


def tukey_weights(
    rows: np.ndarray, inverse: np.ndarray, *, tuning: float = 4.685
) -> np.ndarray | None:
    """Tukey's biweight of each row's residual ``rows · vec(inverse)`` (scale from the MAD).

    None when the residuals' median is zero (an exact fit: nothing to reweight).
    """
    residual = np.asarray(rows, dtype=np.float64) @ np.asarray(inverse).ravel()
    scale = 1.4826 * float(np.median(np.abs(residual)))
    if not scale > 0:
        return None
    z = residual / (tuning * scale)
    return np.where(np.abs(z) < 1.0, (1.0 - z**2) ** 2, 0.0)


def robust_null_vector(
    rows: np.ndarray, *, iterations: int = 10, tuning: float = 4.685
) -> InverseAffineFit:
    """:func:`null_vector` reweighted with Tukey's biweight (``tuning`` × the robust scale).

    Starts from the plain fit; ``n_equations`` counts the rows that keep a weight.
    """
    a = np.asarray(rows, dtype=np.float64)
    fit = null_vector(a)
    for _ in range(iterations):
        weight = tukey_weights(a, fit.inverse, tuning=tuning)
        if weight is None:
            break
        kept = weight > 0
        if np.count_nonzero(kept) < 3:
            break
        previous = fit.inverse
        fit = null_vector(a[kept] * weight[kept, None])
        if abs(float(np.sum(previous * fit.inverse))) > 1.0 - 1e-14:
            break
    return fit


def jacobian_rows(com: np.ndarray, *, smoothing_steps: float = 1.0) -> np.ndarray:
    """The Hann-weighted rows of :func:`symmetry_rows`, ``(Ny, Nx, 4)``, one per scan point.

    Kept on the scan grid so that resampling them by blocks (the bootstrap of
    :mod:`.uncertainty`) sees which point each row came from.
    """
    c = np.asarray(com, dtype=np.float64)
    jac, weight = com_jacobian(c, smoothing_steps=smoothing_steps)
    return symmetry_rows(weight[..., None, None] * jac).reshape(*c.shape[:2], 4)


def _weighted_median(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Per row of ``values`` (R, M): the median of the list with value ``m`` repeated
    ``counts[r, m]`` times (``np.median`` of that list, both middles averaged when even)."""
    order = np.argsort(values, axis=1)
    v = np.take_along_axis(values, order, axis=1)
    cum = np.cumsum(np.take_along_axis(counts, order, axis=1), axis=1)
    total = cum[:, -1]
    lo = np.argmax(cum > ((total - 1) // 2)[:, None], axis=1)
    hi = np.argmax(cum > (total // 2)[:, None], axis=1)
    rows = np.arange(values.shape[0])
    medians: np.ndarray = 0.5 * (v[rows, lo] + v[rows, hi])
    return medians


def robust_null_vectors(
    rows: np.ndarray, counts: np.ndarray, *, iterations: int = 10, tuning: float = 4.685
) -> np.ndarray:
    """:func:`robust_null_vector` of ``R`` resamples at once, ``(R, 2, 2)``.

    Resample ``r`` holds row ``m`` of ``rows`` (M, 4) ``counts[r, m]`` times (a bootstrap);
    each is fitted as ``robust_null_vector(np.repeat(rows, counts[r], axis=0))`` would, with
    the Gram matrix's eigenvectors in place of the SVD (the same null vector) and the same
    stopping rules, but vectorised over the resamples: ~50× faster for a hundred of them.
    """
    a = np.asarray(rows, dtype=np.float64)
    c = np.asarray(counts, dtype=np.float64)
    outer = (a[:, :, None] * a[:, None, :]).reshape(-1, 16)
    # einsum's own loops, not BLAS: these products are small, and a threaded BLAS spends
    # more time waking its threads than computing them (3× slower on a busy 2-core machine).

    def fit(weights: np.ndarray) -> np.ndarray:
        gram = np.einsum("rm,mk->rk", weights, outer).reshape(-1, 4, 4)
        return np.linalg.eigh(gram)[1][:, :, 0]

    vec = fit(c)
    active = np.ones(len(c), dtype=bool)
    for _ in range(iterations):
        if not active.any():
            break
        residual = np.abs(np.einsum("rk,mk->rm", vec[active], a))
        scale = 1.4826 * _weighted_median(residual, c[active])
        ok = scale > 0
        z = residual / (tuning * np.where(ok, scale, 1.0))[:, None]
        weight = np.where(np.abs(z) < 1.0, (1.0 - z**2) ** 2, 0.0)
        ok &= np.sum(c[active] * (weight > 0), axis=1) >= 3
        index = np.flatnonzero(active)[ok]
        new = fit(c[index] * weight[ok] ** 2)
        converged = np.abs(np.sum(new * vec[index], axis=1)) > 1.0 - 1e-14
        vec[index] = new
        active[np.flatnonzero(active)[~ok]] = False
        active[index[converged]] = False
    return vec.reshape(-1, 2, 2)


def fit_inverse_affine(
    com: np.ndarray, *, smoothing_steps: float = 1.0, robust: bool = True
) -> InverseAffineFit:
    """``B = A⁻¹`` up to a factor from CoM maps ``(Ny, Nx, 2)``, by the Jacobian symmetry.

    ``smoothing_steps``: Gaussian σ in scan steps (0 = none); ``robust``: Tukey reweighting.
    """
    rows = jacobian_rows(com, smoothing_steps=smoothing_steps).reshape(-1, 4)
    return robust_null_vector(rows) if robust else null_vector(rows)
