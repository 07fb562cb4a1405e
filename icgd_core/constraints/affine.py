"""Affine constraint (paper EQ6–EQ7): the uniform affine part of one iteration's shifts.

The paper fits ``[dx dy] = [x y 1] A`` with ``A`` 3×2: rows are the coefficients of
x, y (centred positions, Å) and 1; columns are dx and dy.  ``A`` is kept in that (x, y)
order so it reads like the paper, while every (N, 2) array here is (y, x).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._grid import as_vectors

__all__ = ["AffineComponent", "affine_component", "affine_field"]


class AffineComponent(NamedTuple):
    """Result of :func:`affine_component`."""

    shift_A: np.ndarray
    """(N, 2) float64, (y, x) in Å: ``weight · [x y 1] A``."""
    matrix: np.ndarray
    """(3, 2) float64 ``A`` in the paper's order (rows x, y, 1; columns dx, dy); the first two
    rows are dimensionless (Å/Å), the last row is in Å."""


def _design(positions_A: np.ndarray, scan_center_A: np.ndarray) -> np.ndarray:
    centred = positions_A - scan_center_A
    return np.column_stack([centred[:, 1], centred[:, 0], np.ones(len(centred))])


def _center(scan_center_A: np.ndarray) -> np.ndarray:
    center = np.asarray(scan_center_A, dtype=np.float64)
    if center.shape != (2,) or not np.all(np.isfinite(center)):
        raise ValueError(f"scan_center_A must be a finite (y, x) pair in Å, got {scan_center_A!r}")
    return center


def affine_field(
    positions_A: np.ndarray, scan_center_A: np.ndarray, matrix: np.ndarray
) -> np.ndarray:
    """Evaluate ``[x y 1] A`` at positions; returns (N, 2) (y, x) in Å (unweighted)."""
    pos = as_vectors(positions_A, "positions_A")
    a = np.asarray(matrix, dtype=np.float64)
    if a.shape != (3, 2):
        raise ValueError(f"matrix must be the 3×2 affine A (rows x, y, 1), got shape {a.shape}")
    return (_design(pos, _center(scan_center_A)) @ a)[:, ::-1].copy()


def affine_component(
    d_A: np.ndarray, positions_A: np.ndarray, scan_center_A: np.ndarray, weight: float
) -> AffineComponent:
    """Least-squares affine part of the shift vectors, scaled by ``weight`` (W_A).

    ``d_A`` and ``positions_A`` are (N, 2) (y, x) in Å, positions being the ones the shifts
    were computed at; ``scan_center_A`` (y, x) is the origin of the fit (the scan centre).
    The unweighted fit is ``shift_A / weight`` (or :func:`affine_field`); hand
    ``d_A - affine_field(...)`` to the next constraint so the affine class is counted once.
    """
    pos = as_vectors(positions_A, "positions_A")
    d = as_vectors(d_A, "d_A", len(pos))
    if len(pos) < 3:
        raise ValueError(f"affine fit needs at least 3 positions, got {len(pos)}")
    w = float(weight)
    if not np.isfinite(w):
        raise ValueError(f"weight (W_A) must be finite, got {weight!r}")
    design = _design(pos, _center(scan_center_A))
    matrix, *_ = np.linalg.lstsq(design, d[:, ::-1], rcond=None)
    return AffineComponent(shift_A=w * (design @ matrix)[:, ::-1], matrix=matrix)
