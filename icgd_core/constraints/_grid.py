"""Shift vectors (N, 2) <-> scan-grid maps (2, Ny, Nx), validation and frequency grids.

Scan order is row-major, flat index ``n = iy * Nx + ix``; x (axis 1) is the fast axis.
Shift vectors and positions are float64 ``(N, 2)`` arrays of ``(y, x)`` in Å; maps are
``(2, Ny, Nx)`` with component 0 = dy, 1 = dx.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "as_scan_shape",
    "as_scan_step_A",
    "as_vectors",
    "check_k_invA",
    "dct_radius_invA",
    "maps_to_shifts",
    "shifts_to_maps",
]


def as_scan_shape(scan_shape: tuple[int, int], name: str = "scan_shape") -> tuple[int, int]:
    """Validate a scan shape ``(Ny, Nx)`` of positive ints."""
    try:
        ny, nx = (int(v) for v in scan_shape)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (Ny, Nx) of ints, got {scan_shape!r}") from None
    if ny < 1 or nx < 1 or (ny, nx) != tuple(scan_shape):
        raise ValueError(f"{name} must be two positive ints (Ny, Nx), got {scan_shape!r}")
    return ny, nx


def as_scan_step_A(scan_step_A: float | tuple[float, float]) -> tuple[float, float]:
    """Scan step ``(step_y, step_x)`` in Å from a scalar (square raster) or a pair."""
    steps = np.broadcast_to(np.asarray(scan_step_A, dtype=np.float64), (2,))
    if not np.all(np.isfinite(steps)) or np.any(steps <= 0):
        raise ValueError(
            f"scan_step_A must be positive and finite (Å), a scalar or (step_y, step_x); "
            f"got {scan_step_A!r}"
        )
    return float(steps[0]), float(steps[1])


def as_vectors(values: np.ndarray, name: str, n: int | None = None) -> np.ndarray:
    """Validate a finite float ``(N, 2)`` array of (y, x) vectors; returns a float64 view/copy."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2) of (y, x) in Å, got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(
            f"{name} has {arr.shape[0]} rows but {n} are expected "
            "(one per scan position, flat index n = iy * Nx + ix)"
        )
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(arr), axis=1))[0])
        raise ValueError(f"{name} contains NaN or Inf (first at row {bad}); pass finite values")
    return arr


def shifts_to_maps(d_A: np.ndarray, scan_shape: tuple[int, int], name: str = "d_A") -> np.ndarray:
    """(N, 2) shift vectors -> (2, Ny, Nx) maps (dy, dx); validates N = Ny * Nx."""
    ny, nx = as_scan_shape(scan_shape)
    d = as_vectors(d_A, name, ny * nx)
    return np.ascontiguousarray(d.T.reshape(2, ny, nx))


def maps_to_shifts(maps: np.ndarray) -> np.ndarray:
    """(2, Ny, Nx) maps (dy, dx) -> (N, 2) float64 shift vectors in scan order."""
    return np.ascontiguousarray(maps.reshape(2, -1).T, dtype=np.float64)


def dct_radius_invA(scan_shape: tuple[int, int], scan_step_A: tuple[float, float]) -> np.ndarray:
    """|k| in 1/Å of every DCT-II mode of an (Ny, Nx) map.

    Mode ``m`` of a length-N DCT-II is the frequency ``m / (2 N step)`` of the map's
    half-sample mirror extension (period 2N), so the DCT is the FFT of the mirror-padded map.
    """
    (ny, nx), (sy, sx) = scan_shape, scan_step_A
    ky = np.arange(ny) / (2.0 * ny * sy)
    kx = np.arange(nx) / (2.0 * nx * sx)
    return np.hypot(ky[:, None], kx[None, :])


def check_k_invA(k_invA: float, name: str) -> float:
    """Validate a positive finite spatial frequency in 1/Å."""
    k = float(k_invA)
    if not math.isfinite(k) or k <= 0:
        raise ValueError(f"{name} must be a positive spatial frequency in 1/Å, got {k_invA!r}")
    return k
