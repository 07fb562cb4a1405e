"""Nominal scan positions: the raster the instrument believes it scanned.

Frame: the raster is centred on the scan centre, which is the origin ``(0, 0)`` Å unless
``centre_A`` is given. Position ``(iy, ix)`` (flat index ``n = iy * Nx + ix``) is

    centre_A + R(rotation_deg) @ (step_A * (iy - (Ny - 1) / 2), step_A * (ix - (Nx - 1) / 2))

with ``R(θ) = [[cos θ, −sin θ], [sin θ, cos θ]]`` acting on ``(y, x)`` column vectors (see
:func:`rotation_matrix`). The shared multislice data use the same raster translated to the centre
of their simulation cell; compare positions after removing the mean translation.
"""

import numpy as np
import numpy.typing as npt

from icgd_core.conventions import POSITION

__all__ = ["raster_positions", "rotation_matrix", "scan_indices"]


def rotation_matrix(angle_deg: float) -> npt.NDArray[np.float64]:
    """``(2, 2)`` rotation ``[[cos, −sin], [sin, cos]]`` acting on ``(y, x)`` column vectors.

    It turns the x axis toward −y: the angle ``atan2(y, x)`` falls by ``angle_deg``, which is
    counter-clockwise in an image displayed with y down.
    """
    t = np.deg2rad(angle_deg)
    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]], dtype=POSITION)


def scan_indices(scan_shape: tuple[int, int]) -> npt.NDArray[np.int32]:
    """``(N, 2)`` int32 ``(iy, ix)`` of each scan point, row-major (x fastest)."""
    ny, nx = scan_shape
    iy, ix = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    return np.stack([iy.ravel(), ix.ravel()], axis=1).astype(np.int32)


def raster_positions(
    scan_shape: tuple[int, int],
    step_A: float,
    *,
    rotation_deg: float = 0.0,
    centre_A: tuple[float, float] = (0.0, 0.0),
) -> npt.NDArray[np.float64]:
    """The nominal raster ``(N, 2)`` float64 ``(y, x)`` Å, centred on ``centre_A``."""
    ny, nx = scan_shape
    if ny < 1 or nx < 1:
        raise ValueError(f"scan_shape must be positive, got {scan_shape}")
    if not step_A > 0:
        raise ValueError(f"step_A must be > 0, got {step_A}")
    idx = scan_indices(scan_shape).astype(POSITION)
    grid = (idx - np.array([(ny - 1) / 2.0, (nx - 1) / 2.0])) * step_A
    rotated: npt.NDArray[np.float64] = grid @ rotation_matrix(rotation_deg).T
    return rotated + np.asarray(centre_A, dtype=POSITION)
