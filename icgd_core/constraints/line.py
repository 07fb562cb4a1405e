"""Line constraint (paper EQ9 and Fig. 4c): rows of the raster move together.

Flags (a row shifted along the fast axis x) and skips (along the slow axis y) displace a
whole scan row.  Each row (fixed iy) is cut into ``n_pieces`` pieces of (nearly) equal
length along x; both shift components are averaged within each piece and interpolated
linearly between piece centres (constant beyond the outer centres).  One piece gives the
row mean of EQ9.  Pieces are laid out on the scan index ix: the raster is uniform along x.
"""

from __future__ import annotations

import operator

import numpy as np

from ._grid import as_scan_shape, maps_to_shifts, shifts_to_maps

__all__ = ["line_component", "piece_bounds"]


def piece_bounds(nx: int, n_pieces: int) -> np.ndarray:
    """Start indices of the pieces plus ``nx``: (n_pieces + 1,) ints, lengths differ by ≤ 1."""
    try:
        n = operator.index(n_pieces)
    except TypeError:
        raise ValueError(f"n_pieces must be an int, got {n_pieces!r}") from None
    if not 1 <= n <= nx:
        raise ValueError(f"n_pieces must be between 1 and the row length Nx={nx}, got {n}")
    return np.linspace(0, nx, n + 1).round().astype(np.intp)


def _interpolation_matrix(nx: int, bounds: np.ndarray) -> np.ndarray:
    """(Nx, n_pieces) matrix taking piece means to the interpolated row."""
    centres = 0.5 * (bounds[:-1] + bounds[1:] - 1)
    ix = np.arange(nx, dtype=np.float64)
    eye = np.eye(len(centres))
    return np.stack([np.interp(ix, centres, eye[p]) for p in range(len(centres))], axis=1)


def line_component(
    d_A: np.ndarray, scan_shape: tuple[int, int], n_pieces: int, weight: float
) -> np.ndarray:
    """Row-wise piecewise means of the shifts, interpolated along x, times ``weight`` (W_L).

    ``d_A``: (N, 2) (y, x) in Å in scan order; returns (N, 2) float64 in Å.
    """
    ny, nx = as_scan_shape(scan_shape)
    maps = shifts_to_maps(d_A, (ny, nx))
    w = float(weight)
    if not np.isfinite(w):
        raise ValueError(f"weight (W_L) must be finite, got {weight!r}")
    bounds = piece_bounds(nx, n_pieces)
    means = np.add.reduceat(maps, bounds[:-1], axis=2) / np.diff(bounds)
    rows = means @ _interpolation_matrix(nx, bounds).T
    return maps_to_shifts(w * rows)
