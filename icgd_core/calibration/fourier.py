"""The Fourier calibration: at the Bragg peaks of the CoM maps the CoM is longitudinal.

With ``r = A u`` (``u`` nominal scan coordinates in steps, column vectors, (y, x)) and a
crystal ``Φ(r) = Σ_G Φ_G exp(2πi G·r)``, the CoM ``c(u) = κ ∇_r Φ(A u)`` is a sum of plane
waves ``2πi κ Φ_G G exp(2πi q_G·u)`` with scan-frame frequencies ``q_G = Aᵀ G``. Each wave's
(complex) amplitude is parallel to ``G = Bᵀ q_G`` (``B = A⁻¹``), so each peak gives, for the
real and for the imaginary part ``a`` of its amplitude, ``a_y (Bᵀq)_x − a_x (Bᵀq)_y = 0``::

    [−a_x q_y, a_y q_y, −a_x q_x, a_y q_x] · (b11, b12, b21, b22) = 0,

solved like the Jacobian variant (smallest right singular vector; rows weigh with the
peak's amplitude and ``|q|``).

The peak frequencies must be accurate to a small fraction of a Fourier pixel (a field of a
few unit cells puts the first-order peaks only ~3 pixels from DC, and neighbouring peaks
bias each other's maxima by up to ~1 % of ``|q|``). So the peaks found in the zero-padded,
Hann-windowed spectrum only start a variable-projection fit of all of them together:
``W(u) c(u) ≈ W(u) [a_0 + Σ_k a_k cos(2π q_k·u) + b_k sin(2π q_k·u)]``, amplitudes by linear
least squares, frequencies by :func:`scipy.optimize.least_squares`.

The plane-wave model holds for a perfect raster over a perfect crystal. Scan noise and
flags/skips break it globally, and with few peaks there is little to average: on simulated
32 × 32 MoS2 scans with 0.1 Å jitter and/or flags and skips the rotation came out with an
RMS error of ~3–5° against ~0.6–1.7° for the (robust) Jacobian variant, which is the default.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg
import scipy.ndimage
import scipy.optimize

from icgd_core.calibration._window import hann_window
from icgd_core.calibration.jacobian import InverseAffineFit, null_vector
from icgd_core.fft import fft2, fftfreq

__all__ = [
    "LatticeWaves",
    "find_bragg_peaks",
    "fit_inverse_affine_fourier",
    "fit_lattice_waves",
    "longitudinal_rows",
]

# A clean lattice converges in ≤ 15 evaluations; noise may wander, and is refused later.
_MAX_EVALUATIONS = 40


class LatticeWaves(NamedTuple):
    """The plane waves of a CoM map: ``c(u) ≈ offset + Σ_k cos_k cos(2π q_k·u) + sin_k sin(…)``.

    ``q``: ``(P, 2)`` frequencies in cycles per scan step (y, x), one per ± pair;
    ``cos``, ``sin``: ``(P, 2)`` amplitudes (1/Å); ``u`` is measured from the scan centre.
    """

    q: np.ndarray
    cos: np.ndarray
    sin: np.ndarray


def _centred_grid(ny: int, nx: int) -> np.ndarray:
    uy, ux = np.meshgrid(np.arange(ny) - (ny - 1) / 2, np.arange(nx) - (nx - 1) / 2, indexing="ij")
    return np.stack([uy.ravel(), ux.ravel()], axis=1)


def find_bragg_peaks(
    com: np.ndarray,
    *,
    relative_power: float = 0.05,
    min_radius_px: float = 2.5,
    max_peaks: int = 12,
    pad: int = 8,
) -> np.ndarray:
    """Peak frequencies ``(P, 2)`` (cycles per step, half plane) of the CoM power spectrum.

    The spectrum ``|ĉ_y|² + |ĉ_x|²`` of the Hann-windowed, mean-free maps is zero-padded
    ``pad`` times; local maxima (±1 Fourier pixel) beyond ``min_radius_px`` Fourier pixels of
    DC (the window's main lobe is ±2) with at least ``relative_power`` × the strongest
    count; the ``max_peaks`` strongest are returned, coarse to 1/``pad`` pixel.
    """
    c = np.asarray(com, dtype=np.float64)
    ny, nx = c.shape[:2]
    w = hann_window(ny, nx)
    spectrum = fft2(
        w[..., None] * (c - c.mean(axis=(0, 1))), s=(pad * ny, pad * nx), axes=(0, 1),
        norm="backward",
    )
    power = np.sum(np.abs(spectrum) ** 2, axis=-1)
    qy = fftfreq(pad * ny)[:, None]
    qx = fftfreq(pad * nx)[None, :]
    radius_px = np.sqrt((qy * ny) ** 2 + (qx * nx) ** 2)
    power = np.where(radius_px > min_radius_px, power, 0.0)
    if not power.max() > 0:
        return np.zeros((0, 2))
    local_max = scipy.ndimage.maximum_filter(power, size=2 * pad + 1, mode="wrap")
    upper = (qy > 0) | ((qy == 0) & (qx > 0))
    iy, ix = np.nonzero((power == local_max) & (power >= relative_power * power.max()) & upper)
    order = np.argsort(power[iy, ix])[::-1][:max_peaks]
    return np.stack([qy[iy, 0], qx[0, ix]], axis=1)[order]


def fit_lattice_waves(com: np.ndarray, q_start: np.ndarray) -> LatticeWaves:
    """Refine the peak frequencies ``q_start`` (P, 2) by a joint Hann-weighted plane-wave fit."""
    c = np.asarray(com, dtype=np.float64)
    ny, nx = c.shape[:2]
    u = _centred_grid(ny, nx)
    w = hann_window(ny, nx).ravel()
    target = w[:, None] * c.reshape(-1, 2)
    n_peaks = len(q_start)

    def weighted_design(q_flat: np.ndarray) -> np.ndarray:
        phase = 2.0 * np.pi * u @ q_flat.reshape(-1, 2).T
        design = np.concatenate([np.ones((u.shape[0], 1)), np.cos(phase), np.sin(phase)], axis=1)
        weighted: np.ndarray = w[:, None] * design
        return weighted

    def amplitudes_for(design: np.ndarray) -> np.ndarray:
        # Normal equations: the windowed waves are nearly orthogonal (peaks ≥ 2 pixels apart).
        amplitudes: np.ndarray = scipy.linalg.solve(
            design.T @ design, design.T @ target, assume_a="pos"
        )
        return amplitudes

    def residual(q_flat: np.ndarray) -> np.ndarray:
        design = weighted_design(q_flat)
        misfit: np.ndarray = (target - design @ amplitudes_for(design)).ravel()
        return misfit

    q0 = np.asarray(q_start, dtype=np.float64).ravel()
    fit = scipy.optimize.least_squares(
        residual, q0, x_scale=1.0 / max(ny, nx), xtol=1e-12, max_nfev=_MAX_EVALUATIONS
    )
    amplitudes = amplitudes_for(weighted_design(fit.x))
    return LatticeWaves(
        fit.x.reshape(-1, 2), amplitudes[1 : 1 + n_peaks], amplitudes[1 + n_peaks : 1 + 2 * n_peaks]
    )


def longitudinal_rows(waves: LatticeWaves) -> np.ndarray:
    """Two rows per peak (cos and sin amplitude) of the equations for ``vec(B)``."""
    q = waves.q
    rows = [
        np.stack(
            [-a[:, 1] * q[:, 0], a[:, 0] * q[:, 0], -a[:, 1] * q[:, 1], a[:, 0] * q[:, 1]], axis=1
        )
        for a in (waves.cos, waves.sin)
    ]
    return np.concatenate(rows, axis=0)


def fit_inverse_affine_fourier(
    com: np.ndarray, *, relative_power: float = 0.05
) -> InverseAffineFit:
    """``B = A⁻¹`` up to a factor from CoM maps ``(Ny, Nx, 2)``, by longitudinal Bragg waves.

    Raises ValueError when fewer than three Bragg peaks (three directions) are found.
    """
    c = np.asarray(com, dtype=np.float64)
    if c.ndim != 3 or c.shape[2] != 2:
        raise ValueError(f"com: expected (Ny, Nx, 2), got shape {c.shape}")
    peaks = find_bragg_peaks(c, relative_power=relative_power)
    if len(peaks) < 3:
        raise ValueError(
            f"com: found {len(peaks)} Bragg peak(s) in the CoM maps, need at least 3 in "
            "different directions; the Fourier calibration needs an in-focus crystal spanning "
            "several unit cells (use the jacobian method otherwise)"
        )
    return null_vector(longitudinal_rows(fit_lattice_waves(c, peaks)))
