"""The object grid and where each probe window sits on it (see :mod:`icgd_core.conventions`).

A position ``r`` (Å) has fractional object coordinates ``c = (r - origin) / pixel``; its window
covers object pixels ``floor(c) - K//2 + [0, K)`` per axis and the probe carries the sub-pixel
remainder ``c - floor(c)`` (in ``[0, 1)``) as a Fourier phase ramp. The engine also reads a
one-pixel halo around each window for the object gradient of the GD position update.
"""

from dataclasses import dataclass

import numpy as np

__all__ = ["HALO_PX", "ObjectGrid", "Windows", "check_inside", "object_grid", "windows"]

HALO_PX = 1
"""Pixels read beyond each window's edge (central differences of the object)."""


@dataclass(frozen=True)
class ObjectGrid:
    """Shape ``(H, W)`` of the object array and the position of its pixel ``(0, 0)`` in Å."""

    shape: tuple[int, int]
    origin_A: np.ndarray


@dataclass(frozen=True)
class Windows:
    """Integer window starts ``(N, 2)`` (object pixels) and sub-pixel fractions ``(N, 2)``."""

    starts: np.ndarray
    fractions: np.ndarray


def windows(
    positions_A: np.ndarray, origin_A: np.ndarray, pixel_size_A: float, window_px: int
) -> Windows:
    """Window starts (int64) and the probe's sub-pixel shifts in ``[0, 1)`` px, per position."""
    c = (np.asarray(positions_A, dtype=np.float64) - np.asarray(origin_A)) / pixel_size_A
    whole = np.floor(c)
    return Windows(starts=whole.astype(np.int64) - window_px // 2, fractions=c - whole)


def object_grid(
    positions_A: np.ndarray, pixel_size_A: float, window_px: int, margin_px: int
) -> ObjectGrid:
    """The smallest grid holding every window, its halo and ``margin_px`` pixels on each side.

    The margin leaves room for positions to move during position correction.
    """
    positions = np.asarray(positions_A, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2 or positions.shape[0] == 0:
        raise ValueError(f"positions_A: need a non-empty (N, 2) array, got {positions.shape}")
    if margin_px < 0:
        raise ValueError(f"margin_px: need ≥ 0 pixels, got {margin_px}")
    lead = margin_px + HALO_PX + window_px // 2
    origin = positions.min(axis=0) - lead * pixel_size_A
    starts = windows(positions, origin, pixel_size_A, window_px).starts
    low = starts.min(axis=0)
    # Round-off may put the lowest start one pixel early; move the origin back by one then.
    origin = origin - np.where(low < margin_px + HALO_PX, pixel_size_A, 0.0)
    starts = windows(positions, origin, pixel_size_A, window_px).starts
    high = starts.max(axis=0) + window_px + HALO_PX + margin_px
    return ObjectGrid(shape=(int(high[0]), int(high[1])), origin_A=origin)


def check_inside(starts: np.ndarray, object_shape: tuple[int, int], window_px: int) -> None:
    """Raise ``ValueError`` naming the first window (with its halo) that leaves the object."""
    low = starts - HALO_PX
    high = starts + window_px + HALO_PX
    bad = np.any(low < 0, axis=1) | np.any(high > np.asarray(object_shape), axis=1)
    if np.any(bad):
        n = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"positions_A[{n}]: its window (start pixel {tuple(int(v) for v in starts[n])}, "
            f"{window_px} px + {HALO_PX} px halo) leaves the {tuple(object_shape)} object grid "
            f"({int(bad.sum())} positions do); rebuild the object grid with a larger margin"
        )
