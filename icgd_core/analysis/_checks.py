"""Argument checks shared by the precision analysis (:mod:`.columns`, :mod:`.bonds`,
:mod:`.lattice`, :mod:`.precision`): each returns the validated float64 array or raises a
``ValueError`` that says what to pass instead."""

import math

import numpy as np

__all__ = ["check_frame", "check_labels", "check_phase", "check_positions"]


def check_phase(phase: np.ndarray) -> np.ndarray:
    phase = np.asarray(phase)
    if phase.ndim != 2 or min(phase.shape) < 3:
        raise ValueError(f"phase must be a 2D image of at least 3×3 pixels, got shape "
                         f"{phase.shape}: pass one phase slice (e.g. weak_phase_rad(object))")
    if np.iscomplexobj(phase):
        raise ValueError("phase must be real (rad): pass weak_phase_rad(object), not the "
                         "complex object")
    phase = phase.astype(np.float64)
    if not np.all(np.isfinite(phase)):
        raise ValueError(f"phase holds {int(np.sum(~np.isfinite(phase)))} non-finite pixels: "
                         "crop or fill them before the analysis")
    return phase


def check_frame(pixel_size_A: float, origin_A) -> tuple[float, np.ndarray]:
    pixel = float(pixel_size_A)
    if not (math.isfinite(pixel) and pixel > 0):
        raise ValueError(f"pixel_size_A must be a finite length > 0 Å, got {pixel_size_A}")
    origin = np.asarray(origin_A, dtype=np.float64)
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"origin_A must be the finite (y, x) Å of pixel (0, 0), got "
                         f"{origin_A!r}")
    return pixel, origin


def check_positions(positions_A, name: str) -> np.ndarray:
    positions = np.asarray(positions_A, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"{name} must be an (M, 2) array of (y, x) Å, got shape "
                         f"{positions.shape}")
    if not np.all(np.isfinite(positions)):
        raise ValueError(f"{name} holds non-finite rows: drop flagged columns (ok false) "
                         "first")
    return positions


def check_labels(labels, n: int) -> np.ndarray:
    labels = np.asarray(labels)
    if labels.shape != (n,):
        raise ValueError(f"labels must give one species per position ({n}), got shape "
                         f"{labels.shape}")
    return labels
