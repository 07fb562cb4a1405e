"""Low-pass-filter constraint (paper §2.2.3): the smooth, non-uniform part of the shifts.

Edge handling: the two shift maps (dy, dx) on the scan grid are mirror-extended
(half-sample symmetric, period 2N) and Fourier filtered, which is exactly a DCT-II: mode
``m`` is the frequency ``m / (2 N step)``.  Mirror extension keeps the maps continuous
across the edges, so no wrap-around step leaks into the kept band.  Modes with
``|k| < k_cut`` are kept (a hard mask, as in the paper).  A ramp would still become a
triangle wave with corners at the edges, so planes are kept too: the filter is the
orthogonal projection onto span{DCT modes below k_cut, planes a + b·iy + c·ix}, which keeps
both a plane and any band-limited mode exactly and is its own square.  What it loses of a
smooth field is the kink that the mirror puts at an edge where the field's slope (less a
plane) is f': about ``|f'| / (π² k_cut)`` at that edge.
"""

from __future__ import annotations

import numpy as np

from icgd_core.fft import dctn, idctn

from ._grid import (
    as_scan_shape,
    as_scan_step_A,
    check_k_invA,
    dct_radius_invA,
    maps_to_shifts,
    shifts_to_maps,
)

__all__ = ["lpf_component", "lpf_maps"]


def _ramps(shape: tuple[int, int]) -> np.ndarray:
    """(2, Ny, Nx) ramps iy and ix (scan-index units)."""
    ny, nx = shape
    iy, ix = np.meshgrid(
        np.arange(ny, dtype=np.float64), np.arange(nx, dtype=np.float64), indexing="ij"
    )
    return np.stack([iy, ix])


def _dct_low(maps: np.ndarray, keep: np.ndarray) -> np.ndarray:
    coeffs = dctn(maps)
    coeffs *= keep
    return idctn(coeffs)


def lpf_maps(
    maps: np.ndarray, scan_step_A: float | tuple[float, float], k_cut_invA: float
) -> np.ndarray:
    """Low-pass (C, Ny, Nx) maps on a raster with the given step; see the module docstring.

    The orthogonal projection onto {DCT modes with |k| < k_cut} + {planes}; idempotent.
    """
    k_cut = check_k_invA(k_cut_invA, "k_cut_invA")
    step = as_scan_step_A(scan_step_A)
    maps = np.asarray(maps, dtype=np.float64)
    if maps.ndim < 2 or not np.all(np.isfinite(maps)):
        raise ValueError(f"maps must be finite (..., Ny, Nx) scan-grid maps, got {maps.shape}")
    shape = maps.shape[-2:]
    keep = dct_radius_invA(shape, step) < k_cut
    low = _dct_low(maps, keep)
    ramps = _ramps(shape)
    ramps_out = (ramps - _dct_low(ramps, keep)).reshape(2, -1).T  # the planes outside the band
    flat = maps.reshape(-1, shape[0] * shape[1])
    coef, *_ = np.linalg.lstsq(ramps_out, (flat - low.reshape(flat.shape)).T, rcond=1e-10)
    return low + (ramps_out @ coef).T.reshape(maps.shape)


def lpf_component(
    d_A: np.ndarray,
    scan_shape: tuple[int, int],
    scan_step_A: float | tuple[float, float],
    k_cut_invA: float,
) -> np.ndarray:
    """Spatial frequencies ``|k| < k_cut_invA`` (1/Å) of the shift vectors on the scan grid.

    ``d_A``: (N, 2) (y, x) in Å in scan order; ``scan_step_A``: scalar or (step_y, step_x)
    in Å.  Returns (N, 2) float64 in Å.
    """
    maps = shifts_to_maps(d_A, as_scan_shape(scan_shape))
    return maps_to_shifts(lpf_maps(maps, scan_step_A, k_cut_invA))
