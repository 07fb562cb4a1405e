"""Centre-of-mass (CoM) maps of diffraction patterns, in 1/Å.

For a thin phase object the CoM of the whole pattern is
``(1/2π) ∫ |P(r − r_p)|² ∇φ(r) dr / ∫ |P|²`` (spatial frequencies in cycles/Å, numpy's FFT
sign): the gradient of the probe-smoothed phase at the probe position, pointing up the
phase, towards atom columns. This holds at any defocus (the probe's own term
``Im(P* ∇P)`` integrates to a constant); only the smoothing kernel ``|P|²`` changes. A
bright-field mask (``mask_radius_invA``) keeps only the disc, which cuts shot noise from the
dark field at the price of exactness.

:func:`com_shot_noise` is the CoM's Poisson noise for counted data: with ``n_k`` counts at
frequency ``k`` and ``N = Σ n_k``, ``var(c) = Σ n_k (k − c)² / N²`` per axis, the spread of the
pattern over its counts.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

from icgd_core.fft import fftfreq

__all__ = ["PatternLayout", "com_maps", "com_shot_noise"]

_CHUNK_ELEMENTS = 2**22  # float64 working set per chunk: 32 MiB (bounded beside the patterns)


class PatternLayout(StrEnum):
    """Where zero spatial frequency sits in a pattern."""

    NUMPY = "numpy"
    """Pixel ``(0, 0)`` (ifftshifted, the engine's layout after loading)."""
    DETECTOR = "detector"
    """Pixel ``(K // 2, K // 2)`` (fftshifted, as detectors record)."""


def _frequencies_invA(size: int, pixel_invA: float, layout: PatternLayout) -> np.ndarray:
    if layout is PatternLayout.NUMPY:
        return fftfreq(size, d=1.0 / (size * pixel_invA))
    elif layout is PatternLayout.DETECTOR:
        return (np.arange(size) - size // 2) * pixel_invA
    else:
        raise ValueError(f"layout: unknown pattern layout {layout!r}")


def com_maps(
    patterns: np.ndarray,
    scan_shape: tuple[int, int],
    pixel_invA: float,
    *,
    layout: PatternLayout = PatternLayout.NUMPY,
    mask_radius_invA: float | None = None,
) -> np.ndarray:
    """CoM ``(Ny, Nx, 2)`` float64 of ``(k_y, k_x)`` in 1/Å, one per scan point.

    ``patterns``: ``(N, Ky, Kx)`` or ``(Ny, Nx, Ky, Kx)`` intensities in scan order
    (``n = iy * Nx + ix``); ``pixel_invA``: detector pixel in 1/Å; ``layout``: where zero
    frequency is; ``mask_radius_invA``: if given, only pixels with ``|k| ≤`` it count.
    The input is read in chunks and never copied whole.
    """
    data = np.asarray(patterns)
    ny, nx = (int(v) for v in scan_shape)
    if data.ndim == 4:
        if data.shape[:2] != (ny, nx):
            raise ValueError(
                f"patterns: scan axes {data.shape[:2]} differ from scan_shape {(ny, nx)}"
            )
        data = data.reshape(ny * nx, *data.shape[2:])
    if data.ndim != 3 or data.shape[0] != ny * nx:
        raise ValueError(
            f"patterns: expected (N, K, K) with N = Ny·Nx = {ny * nx} or (Ny, Nx, K, K), "
            f"got shape {np.shape(patterns)}"
        )
    if not pixel_invA > 0:
        raise ValueError(f"pixel_invA: must be > 0, got {pixel_invA}")
    ky = _frequencies_invA(data.shape[1], pixel_invA, layout)
    kx = _frequencies_invA(data.shape[2], pixel_invA, layout)
    mask = None
    if mask_radius_invA is not None:
        if not mask_radius_invA > 0:
            raise ValueError(f"mask_radius_invA: must be > 0, got {mask_radius_invA}")
        mask = (ky[:, None] ** 2 + kx[None, :] ** 2 <= mask_radius_invA**2).astype(np.float64)
    com = np.empty((data.shape[0], 2), dtype=np.float64)
    step = max(1, _CHUNK_ELEMENTS // (data.shape[1] * data.shape[2]))
    for start in range(0, data.shape[0], step):
        chunk = data[start : start + step].astype(np.float64)
        if mask is not None:
            chunk *= mask
        total = chunk.sum(axis=(1, 2))
        bad = np.flatnonzero(~(total > 0) | ~np.isfinite(total))
        if bad.size:
            n = start + int(bad[0])
            raise ValueError(
                f"patterns: pattern {n} (iy={n // nx}, ix={n % nx}) has a total intensity of "
                f"{total[bad[0]]} inside the mask; every pattern needs positive, finite counts"
            )
        com[start : start + step, 0] = chunk.sum(axis=2) @ ky / total
        com[start : start + step, 1] = chunk.sum(axis=1) @ kx / total
    return com.reshape(ny, nx, 2)


def com_shot_noise(
    patterns: np.ndarray,
    scan_shape: tuple[int, int],
    pixel_invA: float,
    *,
    layout: PatternLayout = PatternLayout.NUMPY,
) -> float | None:
    """RMS Poisson noise (1/Å, per CoM component) of :func:`com_maps`, or none if not counted.

    Counted data are intensities that are all whole numbers (as the engine's ``auto`` noise
    model decides); noise-free simulations (fractions of the probe) give none: their CoM has
    no shot noise to estimate. Read in chunks, like :func:`com_maps` (call that first: it
    checks the input).
    """
    data = np.asarray(patterns)
    ny, nx = (int(v) for v in scan_shape)
    data = data.reshape(ny * nx, *data.shape[-2:])
    ky = _frequencies_invA(data.shape[1], pixel_invA, layout)
    kx = _frequencies_invA(data.shape[2], pixel_invA, layout)
    variance = 0.0
    step = max(1, _CHUNK_ELEMENTS // (data.shape[1] * data.shape[2]))
    for start in range(0, data.shape[0], step):
        chunk = data[start : start + step].astype(np.float64)
        if not np.all(np.mod(chunk, 1.0) == 0.0):
            return None
        total = chunk.sum(axis=(1, 2))
        py, px = chunk.sum(axis=2), chunk.sum(axis=1)
        cy, cx = py @ ky / total, px @ kx / total
        spread_y = py @ ky**2 / total - cy**2
        spread_x = px @ kx**2 / total - cx**2
        variance += float(np.sum((spread_y + spread_x) / (2.0 * total)))
    return float(np.sqrt(variance / data.shape[0]))
