"""Automatic LPF cut-off ``k_l`` from the object's first Bragg peak (paper Fig. 5a).

The phase of the object (its global phase removed) loses its mean, is multiplied by a 2D
Hann window (so the edges of the field of view do not leak along the axes) and Fourier
transformed.  The power spectrum's local maxima with ``|k| >= k_min_invA`` (and at least
two Fourier pixels from DC: the envelope of the scanned region lives below) and a power of
at least ``relative_power`` × the strongest such maximum are the Bragg peaks; the one
nearest to DC is the first Bragg peak.  Nearest, not strongest: for MoS2 the {110}
peak at √3 × the first can be the brighter one.  Its position is refined to a fraction of
a pixel by a parabola through the log-power of the neighbours along each axis.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.ndimage

from icgd_core.fft import fft2, fftfreq

__all__ = ["BraggCutoff", "bragg_cutoff_invA"]


class BraggCutoff(NamedTuple):
    """Result of :func:`bragg_cutoff_invA`; both in 1/Å."""

    k_cut_invA: float
    k_bragg_invA: float


def _refine(power: np.ndarray, iy: int, ix: int) -> tuple[float, float]:
    """Sub-pixel offsets (dy, dx) in pixels of a peak from log-parabolas, wrapping around."""
    ny, nx = power.shape
    offsets = []
    for prev, mid, nxt in (
        (power[(iy - 1) % ny, ix], power[iy, ix], power[(iy + 1) % ny, ix]),
        (power[iy, (ix - 1) % nx], power[iy, ix], power[iy, (ix + 1) % nx]),
    ):
        lp, lm, ln = np.log(np.maximum([prev, mid, nxt], np.finfo(np.float64).tiny))
        curvature = lp - 2 * lm + ln
        step = 0.5 * (lp - ln) / curvature if curvature < 0 else 0.0
        offsets.append(float(np.clip(step, -0.5, 0.5)))
    return offsets[0], offsets[1]


def bragg_cutoff_invA(
    object_complex: np.ndarray,
    pixel_size_A: float,
    fraction: float,
    *,
    k_min_invA: float = 0.1,
    relative_power: float = 0.1,
) -> BraggCutoff:
    """``k_l = fraction · |k_Bragg|`` from the first Bragg peak of the object's phase.

    ``object_complex``: (H, W) complex transmission function; ``pixel_size_A``: its pixel in
    Å; ``fraction`` in (0, 1]; ``k_min_invA``: frequencies below it (d-spacings above
    1/k_min Å) are ignored; ``relative_power`` in (0, 1]: the weakest peak, relative to the
    strongest, that still counts.  Raises ValueError when no peak is found.
    """
    obj = np.asarray(object_complex)
    if obj.ndim != 2 or min(obj.shape) < 8:
        raise ValueError(f"object_complex must be a 2D array of at least 8×8, got {obj.shape}")
    if not np.all(np.isfinite(obj)):
        raise ValueError("object_complex contains NaN or Inf; pass a finite object")
    px = float(pixel_size_A)
    if not np.isfinite(px) or px <= 0:
        raise ValueError(f"pixel_size_A must be a positive length in Å, got {pixel_size_A!r}")
    if not 0 < float(fraction) <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
    if not 0 < float(relative_power) <= 1:
        raise ValueError(f"relative_power must be in (0, 1], got {relative_power!r}")

    mean = np.mean(obj)
    phase = np.angle(obj * np.exp(-1j * np.angle(mean))) if mean != 0 else np.angle(obj)
    phase = phase - phase.mean()
    ny, nx = phase.shape
    window = np.outer(np.hanning(ny), np.hanning(nx))
    power = np.abs(fft2(phase * window, norm="backward")) ** 2

    fy, fx = fftfreq(ny, px), fftfreq(nx, px)
    radius = np.hypot(fy[:, None], fx[None, :])
    pixel_invA = max(1.0 / (ny * px), 1.0 / (nx * px))
    valid = radius >= max(float(k_min_invA), 2.0 * pixel_invA)
    is_max = power == scipy.ndimage.maximum_filter(power, size=3, mode="wrap")
    maxima = valid & is_max & (power > 0)
    if not np.any(maxima):
        raise ValueError(
            f"no Bragg peak above k_min_invA={k_min_invA} 1/Å within the Nyquist frequency "
            f"{0.5 / px:.3g} 1/Å of this object; lower k_min_invA or set k_l explicitly"
        )
    candidates = maxima & (power >= float(relative_power) * power[maxima].max())
    iys, ixs = np.nonzero(candidates)
    order = np.argsort(radius[iys, ixs], kind="stable")
    iy, ix = int(iys[order[0]]), int(ixs[order[0]])
    dy, dx = _refine(power, iy, ix)
    k_bragg = float(np.hypot(fy[iy] + dy / (ny * px), fx[ix] + dx / (nx * px)))
    return BraggCutoff(k_cut_invA=float(fraction) * k_bragg, k_bragg_invA=k_bragg)
