"""Argument checks shared by the precision analysis (:mod:`.columns`, :mod:`.bonds`,
:mod:`.lattice`, :mod:`.precision`): each returns the validated float64 array or raises a
``ValueError`` that says what to pass instead."""

import math

import numpy as np
import numpy.typing as npt

__all__ = ["check_frame", "check_labels", "check_phase", "check_positions"]


def check_phase(phase: npt.ArrayLike) -> npt.NDArray[np.float64]:
    given = np.asarray(phase)
    if given.ndim != 2 or min(given.shape) < 3:
        raise ValueError(f"phase must be a 2D image of at least 3×3 pixels, got shape "
                         f"{given.shape}: pass one phase slice (e.g. weak_phase_rad(object))")
    if np.iscomplexobj(given):
        raise ValueError("phase must be real (rad): pass weak_phase_rad(object), not the "
                         "complex object")
    checked = given.astype(np.float64)
    if not np.all(np.isfinite(checked)):
        raise ValueError(f"phase holds {int(np.sum(~np.isfinite(checked)))} non-finite pixels: "
                         "crop or fill them before the analysis")
    return checked


def check_frame(
    pixel_size_A: float, origin_A: npt.ArrayLike
) -> tuple[float, npt.NDArray[np.float64]]:
    pixel = float(pixel_size_A)
    if not (math.isfinite(pixel) and pixel > 0):
        raise ValueError(f"pixel_size_A must be a finite length > 0 Å, got {pixel_size_A}")
    origin = np.asarray(origin_A, dtype=np.float64)
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"origin_A must be the finite (y, x) Å of pixel (0, 0), got "
                         f"{origin_A!r}")
    return pixel, origin


def check_positions(positions_A: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    positions = np.asarray(positions_A, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"{name} must be an (M, 2) array of (y, x) Å, got shape "
                         f"{positions.shape}")
    if not np.all(np.isfinite(positions)):
        raise ValueError(f"{name} holds non-finite rows: drop flagged columns (ok false) "
                         "first")
    return positions


def check_labels(labels: npt.ArrayLike, n: int) -> npt.NDArray[np.generic]:
    checked = np.asarray(labels)
    if checked.shape != (n,):
        raise ValueError(f"labels must give one species per position ({n}), got shape "
                         f"{checked.shape}")
    return checked
