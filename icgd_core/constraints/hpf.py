"""High-pass-filter constraint (paper §2.2.4): scan noise without the correlation effect.

Applied once, to the shifts accumulated by plain GD (``positions_C - positions_B``).  The
correlation effect appears as "Bragg peaks" in the summed power spectrum of the (dy, dx)
maps; scan noise is a flat background.

1. High-pass: ``maps - lpf_maps(maps)``, i.e. the maps lose their planes and every DCT mode
   with ``|k| < k_cut`` (the exact complement of :func:`.lpf.lpf_maps`, so LPF and HPF never
   count a frequency twice).
2. Detect (the paper's rule): summed power spectrum ``|F_y|² + |F_x|²``, radially binned;
   in each bin a pixel whose power exceeds ``threshold ×`` the mean of the bin's other
   pixels is a Bragg peak.  The bin level starts from the median (robust when a few peaks
   hold most of a bin's power), then the mean of the unflagged pixels is iterated.
3. Suppress, by ``method``:

   * ``HpfMethod.FIT`` (default): detection runs on a Hann-windowed, twice zero-padded
     spectrum, where a lattice peak is compact; every flagged local maximum gives a peak
     frequency.  The lattice pattern, sinusoids at those frequencies with quadratic
     envelopes (so slowly varying amplitude and sub-pixel frequency errors are absorbed),
     high-passed like the maps, is least-squares fitted to both maps and subtracted.  What
     stays at the peak frequencies is the noise that was there, which is what the paper's
     "rescale to the bin mean" aims at, without the leakage tails that a per-pixel rescale
     leaves when the lattice is not on the Fourier grid.  The fit also absorbs the noise's
     projection on its ``12 · J`` basis functions (J peaks): ``σ·√(12 J / N)`` rms; J is
     capped at N / 48 (the strongest peaks) so the fit never absorbs more than 1/4 of it, and
     at :data:`MAX_FIT_PEAKS`, which bounds its memory.
   * ``HpfMethod.RESCALE``: the paper's recipe on the periodic FFT of the high-passed maps:
     flagged coefficients are rescaled (phase kept) so that their summed power equals the
     mean of the bin's unflagged pixels.

For white noise both spectra are χ² with 4 degrees of freedom per pixel (two complex
components), so a fraction ``exp(-2t)(1 + 2t)`` of the pixels exceeds ``t ×`` the mean
(5·10⁻⁴ at t = 5).
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import numpy as np
import scipy.ndimage
import scipy.special

from icgd_core.fft import fft2, fftfreq, ifft2

from ._grid import as_scan_shape, as_scan_step_A, check_k_invA, maps_to_shifts, shifts_to_maps
from .lpf import lpf_maps

__all__ = ["MAX_FIT_PEAKS", "HpfMaps", "HpfMethod", "hpf_component", "hpf_maps"]

MAX_FIT_PEAKS = 32
"""The most peaks ``HpfMethod.FIT`` fits (the strongest), beside its N / 48 cap: a crystal's
half-plane holds a few strong reflections inside the band (MoS₂: 3–9), and each fitted peak
costs about 0.5 kB per scan position (its 12 basis maps, their high-pass and the
least-squares copies), which :mod:`icgd_core.memory` counts."""

_MAX_FLAG_ROUNDS = 100
_PAD = 2
_ENVELOPE_TERMS = 6  # 1, u, v, u², uv, v²
# Spectral power below this fraction of the maps' energy is round-off of the high-pass.
_ROUNDOFF_POWER = 1e-20
# mean / median of a χ² variable with 4 degrees of freedom (Gamma(2)): robust bin level.
_MEAN_OVER_MEDIAN = 2.0 / float(scipy.special.gammaincinv(2.0, 0.5))


class HpfMethod(enum.Enum):
    """How Bragg peaks are suppressed; see the module docstring."""

    FIT = "fit"
    RESCALE = "rescale"


class HpfMaps(NamedTuple):
    """Result of :func:`hpf_maps`."""

    maps: np.ndarray
    """(2, Ny, Nx) float64 HPF-constrained (dy, dx) maps in Å."""
    peaks_invA: np.ndarray
    """(J, 2) float64 (k_y, k_x) in 1/Å of the suppressed Bragg peaks, one of each ±k pair
    (FIT: refined peak frequencies; RESCALE: every flagged Fourier pixel)."""


def _flag_peaks(
    power: np.ndarray, bins: np.ndarray, threshold: float, floor: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per radial bin, flag power above ``threshold ×`` the mean of the unflagged rest.

    Power at or below ``floor`` (round-off) is never flagged.  Returns the flags and, per
    bin index, the mean power of the unflagged pixels.
    """
    labels = np.unique(bins)
    n_bins = int(labels.max()) + 1
    level = np.zeros(n_bins)
    level[labels] = _MEAN_OVER_MEDIAN * np.asarray(
        scipy.ndimage.median(power, labels=bins, index=labels)
    )
    above_floor = power > floor
    flags = (power > threshold * level[bins]) & above_floor
    for _ in range(_MAX_FLAG_ROUNDS):
        keep = ~flags
        counts = np.bincount(bins, keep.astype(np.float64), n_bins)
        level = np.bincount(bins, power * keep, n_bins) / np.maximum(counts, 1.0)
        new_flags = (power > threshold * level[bins]) & above_floor
        if np.array_equal(new_flags, flags):
            break
        flags = new_flags
    return flags, level


def _radial_bins(fy: np.ndarray, fx: np.ndarray, mask: np.ndarray) -> np.ndarray:
    width = max(abs(fy[1] - fy[0]), abs(fx[1] - fx[0]))
    return (np.hypot(fy[:, None], fx[None, :])[mask] / width).astype(np.intp)


def _parabola(prev: float, mid: float, nxt: float) -> float:
    lp, lm, ln = np.log(np.maximum([prev, mid, nxt], np.finfo(np.float64).tiny))
    curvature = lp - 2.0 * lm + ln
    return float(np.clip(0.5 * (lp - ln) / curvature, -0.5, 0.5)) if curvature < 0 else 0.0


def _detect(
    high: np.ndarray, step: tuple[float, float], k_cut: float, threshold: float, floor: float
) -> np.ndarray:
    """Bragg-peak frequencies (J, 2) (k_y, k_x) of high-passed maps, half plane, strongest first."""
    ny, nx = high.shape[-2:]
    my, mx = _PAD * ny, _PAD * nx
    window = np.outer(np.hanning(ny), np.hanning(nx))
    power = np.sum(np.abs(fft2(high * window, s=(my, mx), norm="backward")) ** 2, axis=0)
    fy, fx = fftfreq(my, step[0]), fftfreq(mx, step[1])
    usable = np.hypot(fy[:, None], fx[None, :]) >= k_cut
    if not np.any(usable):
        return np.zeros((0, 2))
    flags = np.zeros(power.shape, dtype=bool)
    flags[usable] = _flag_peaks(power[usable], _radial_bins(fy, fx, usable), threshold, floor)[0]
    half = (fy[:, None] > 0) | ((fy[:, None] == 0) & (fx[None, :] > 0))
    flags &= half & (power == scipy.ndimage.maximum_filter(power, size=3, mode="wrap"))
    iys, ixs = np.nonzero(flags)
    order = np.argsort(-power[iys, ixs], kind="stable")
    peaks = []
    for iy, ix in zip(iys[order], ixs[order], strict=True):
        dy = _parabola(power[iy - 1, ix], power[iy, ix], power[(iy + 1) % my, ix])
        dx = _parabola(power[iy, ix - 1], power[iy, ix], power[iy, (ix + 1) % mx])
        peaks.append((fy[iy] + dy / (my * step[0]), fx[ix] + dx / (mx * step[1])))
    return np.asarray(peaks, dtype=np.float64).reshape(-1, 2)


def _fit_and_remove(
    high: np.ndarray, step: tuple[float, float], k_cut: float, peaks_invA: np.ndarray
) -> np.ndarray:
    ny, nx = high.shape[-2:]
    iy, ix = np.meshgrid(
        np.arange(ny, dtype=np.float64), np.arange(nx, dtype=np.float64), indexing="ij"
    )
    u = 2.0 * iy / max(ny - 1, 1) - 1.0
    v = 2.0 * ix / max(nx - 1, 1) - 1.0
    envelopes = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v])
    ky, kx = peaks_invA[:, 0, None, None], peaks_invA[:, 1, None, None]
    phase = 2.0 * np.pi * (ky * (iy * step[0]) + kx * (ix * step[1]))
    waves = np.concatenate([np.cos(phase), np.sin(phase)])  # (2J, Ny, Nx)
    basis = (envelopes[None] * waves[:, None]).reshape(-1, ny, nx)
    basis = basis - lpf_maps(basis, step, k_cut)
    design = basis.reshape(len(basis), -1).T
    coef, *_ = np.linalg.lstsq(design, high.reshape(2, -1).T, rcond=None)
    return high - (design @ coef).T.reshape(high.shape)


def _rescale(
    high: np.ndarray, step: tuple[float, float], k_cut: float, threshold: float, floor: float
) -> tuple[np.ndarray, np.ndarray]:
    ny, nx = high.shape[-2:]
    coeffs = fft2(high, norm="backward")
    power = np.sum(np.abs(coeffs) ** 2, axis=0)
    fy, fx = fftfreq(ny, step[0]), fftfreq(nx, step[1])
    usable = np.hypot(fy[:, None], fx[None, :]) >= k_cut
    if not np.any(usable):
        return high.copy(), np.zeros((0, 2))
    bins = _radial_bins(fy, fx, usable)
    flags, level = _flag_peaks(power[usable], bins, threshold, floor)
    factor = np.ones(power.shape)
    factor[usable] = np.where(flags, np.sqrt(level[bins] / np.maximum(power[usable], 1e-300)), 1.0)
    peak_mask = np.zeros(power.shape, dtype=bool)
    peak_mask[usable] = flags
    half = (fy[:, None] > 0) | ((fy[:, None] == 0) & (fx[None, :] > 0))
    iys, ixs = np.nonzero(peak_mask & half)
    peaks = np.column_stack([fy[iys], fx[ixs]]).astype(np.float64).reshape(-1, 2)
    return ifft2(coeffs * factor, norm="backward").real, peaks


def hpf_maps(
    maps: np.ndarray,
    scan_step_A: float | tuple[float, float],
    k_cut_invA: float,
    threshold: float,
    *,
    method: HpfMethod = HpfMethod.FIT,
) -> HpfMaps:
    """HPF of (2, Ny, Nx) shift maps (dy, dx) in Å; see the module docstring."""
    k_cut = check_k_invA(k_cut_invA, "k_cut_invA")
    t = float(threshold)
    if not np.isfinite(t) or t <= 1.0:
        raise ValueError(
            f"threshold is a multiple of the radial mean power and must exceed 1, got {threshold!r}"
        )
    step = as_scan_step_A(scan_step_A)
    maps = np.asarray(maps, dtype=np.float64)
    if maps.ndim != 3 or maps.shape[0] != 2:
        raise ValueError(f"maps must have shape (2, Ny, Nx) = (dy, dx) maps, got {maps.shape}")
    if not np.all(np.isfinite(maps)):
        raise ValueError("maps contain NaN or Inf; pass finite shifts")
    high = maps - lpf_maps(maps, step, k_cut)
    floor = _ROUNDOFF_POWER * float(np.sum(maps**2))
    if method is HpfMethod.FIT:
        peaks = _detect(high, step, k_cut, t, floor)
        max_peaks = min(high[0].size // (4 * 2 * _ENVELOPE_TERMS), MAX_FIT_PEAKS)
        peaks = peaks[:max_peaks]
        out = _fit_and_remove(high, step, k_cut, peaks) if len(peaks) else high
        return HpfMaps(out, peaks)
    elif method is HpfMethod.RESCALE:
        out, peaks = _rescale(high, step, k_cut, t, floor)
        return HpfMaps(out, peaks)
    else:
        raise ValueError(f"unknown HPF method {method!r}; use a member of HpfMethod")


def hpf_component(
    D_A: np.ndarray,
    scan_shape: tuple[int, int],
    scan_step_A: float | tuple[float, float],
    k_cut_invA: float,
    threshold: float,
    *,
    method: HpfMethod = HpfMethod.FIT,
) -> np.ndarray:
    """HPF-constrained shifts from accumulated GD shifts ``D_A`` (N, 2) (y, x) in Å.

    ``scan_step_A``: scalar or (step_y, step_x) in Å; ``k_cut_invA``: the LPF cut-off in 1/Å
    (the HPF keeps only ``|k| >= k_cut``); ``threshold``: a pixel is a Bragg peak when its
    power exceeds this multiple of its radial bin's mean (the paper's rule; 5 flags about
    5·10⁻⁴ of white-noise pixels).  Returns (N, 2) float64 in Å.
    """
    maps = shifts_to_maps(D_A, as_scan_shape(scan_shape), name="D_A")
    return maps_to_shifts(hpf_maps(maps, scan_step_A, k_cut_invA, threshold, method=method).maps)
