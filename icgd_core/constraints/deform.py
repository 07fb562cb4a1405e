"""Object deformation (paper EQ8): move the object with the affine + LPF position updates.

The feature that was under scan position ``r_i`` must end up under ``r_i + d_i``.  The
displacement field ``u(r)`` on the object grid is built in two parts:

* the least-squares affine part of ``d`` (exact everywhere, extrapolated linearly), and
* the residual ``d_i - affine(r_i)``, laid out on the scan grid (the raster's index
  (iy, ix) is mapped to Å by an affine fit of the positions to their indices) and
  evaluated by a cubic spline of the scan-grid maps, constant beyond the scan.  A position
  off the fitted raster by δ sees its residual at r_i + δ: an error |∇residual|·|δ|, tiny
  for the smooth LPF part.

An exactly affine ``d`` therefore gives an exactly affine field.  The deformed object is
``o'(q) = o(s)`` where ``s + u(s) = q``: ``s`` is solved by inverting the affine part exactly
and by fixed-point steps for the (small, smooth) residual until they move ``s`` by less
than 1e-6 Å; real and imaginary parts of ``o`` are sampled at ``s`` with
``scipy.ndimage.map_coordinates`` (cubic spline).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
import scipy.ndimage

from ._grid import as_scan_shape, as_vectors, shifts_to_maps

__all__ = ["Boundary", "deform_object", "displacement_field_A"]

_MAX_FIXED_POINT_STEPS = 10
_FIXED_POINT_TOL_A = 1e-6
_SPLINE_ORDER: Final = 3


class Boundary(enum.Enum):
    """How the object is continued where the inverse map leaves its grid."""

    NEAREST = "nearest"
    """Repeat the edge pixel."""
    REFLECT = "reflect"
    """Mirror about the edge (half-sample symmetric)."""


def _scipy_mode(boundary: Boundary) -> Literal["nearest", "reflect"]:
    if boundary is Boundary.NEAREST:
        return "nearest"
    elif boundary is Boundary.REFLECT:
        return "reflect"
    else:
        raise ValueError(f"unknown boundary {boundary!r}; use a member of Boundary")


@dataclass(frozen=True)
class _Field:
    """Smooth displacement field u(r) (Å) built from shifts at raster positions."""

    center_A: np.ndarray  # (2,) (y, x) origin of the affine part
    jacobian: np.ndarray  # (2, 2) du/dr, (y, x) × (y, x)
    offset_A: np.ndarray  # (2,) u at center_A from the affine part
    residual_maps: np.ndarray | None  # (2, Ny, Nx) spline coefficients, or None if ~0
    grid_origin_A: np.ndarray  # (2,) position of scan index (0, 0)
    grid_inverse: np.ndarray  # (2, 2) Å -> fractional scan index (iy, ix)

    def affine(self, points_A: np.ndarray) -> np.ndarray:
        return (points_A - self.center_A) @ self.jacobian.T + self.offset_A

    def residual(self, points_A: np.ndarray) -> np.ndarray:
        if self.residual_maps is None:
            return np.zeros_like(points_A)
        index = ((points_A - self.grid_origin_A) @ self.grid_inverse.T).T
        return np.stack(
            [
                scipy.ndimage.map_coordinates(
                    m, index, order=_SPLINE_ORDER, mode="nearest", prefilter=False
                )
                for m in self.residual_maps
            ],
            axis=-1,
        )

    def __call__(self, points_A: np.ndarray) -> np.ndarray:
        return self.affine(points_A) + self.residual(points_A)

    def inverse(self, targets_A: np.ndarray) -> np.ndarray:
        """Points s with s + u(s) = targets (affine part exact, residual by fixed point)."""
        inv = np.linalg.inv(np.eye(2) + self.jacobian)
        base = (targets_A - self.offset_A + self.center_A @ self.jacobian.T) @ inv.T
        if self.residual_maps is None:
            return base
        points = base - self.residual(base) @ inv.T
        for _ in range(_MAX_FIXED_POINT_STEPS):
            new = base - self.residual(points) @ inv.T
            change = float(np.abs(new - points).max())
            points = new
            if change < _FIXED_POINT_TOL_A:
                break
        return points


def _build_field(
    positions_A: np.ndarray, displacement_A: np.ndarray, scan_shape: tuple[int, int]
) -> _Field:
    ny, nx = as_scan_shape(scan_shape)
    if ny < 2 or nx < 2:
        raise ValueError(f"deformation needs a 2D raster (Ny, Nx ≥ 2), got scan_shape={scan_shape}")
    pos = as_vectors(positions_A, "positions_A", ny * nx)
    d = as_vectors(displacement_A, "displacement_A", ny * nx)

    center = pos.mean(axis=0)
    design = np.column_stack([pos - center, np.ones(len(pos))])
    coef, *_ = np.linalg.lstsq(design, d, rcond=None)
    jacobian, offset = coef[:2].T, coef[2]
    residual = d - design @ coef

    iy, ix = np.divmod(np.arange(ny * nx), nx)
    index_design = np.column_stack([iy, ix, np.ones(ny * nx)]).astype(np.float64)
    grid, *_ = np.linalg.lstsq(index_design, pos, rcond=None)
    grid_matrix = grid[:2].T  # column j: Å per unit of index j
    if abs(np.linalg.det(grid_matrix)) < 1e-12 * np.abs(grid_matrix).max() ** 2:
        raise ValueError("positions_A do not span a 2D raster; check positions and scan_shape")

    scale = max(float(np.abs(d).max()), np.finfo(np.float64).tiny)
    maps = None
    if np.abs(residual).max() > 1e-12 * scale:
        maps = np.stack(
            [
                scipy.ndimage.spline_filter(m, order=_SPLINE_ORDER, mode="nearest")
                for m in shifts_to_maps(residual, (ny, nx), "displacement_A residual")
            ]
        )
    return _Field(
        center_A=center,
        jacobian=jacobian,
        offset_A=offset,
        residual_maps=maps,
        grid_origin_A=grid[2],
        grid_inverse=np.linalg.inv(grid_matrix),
    )


def _pixel_centres_A(
    shape: tuple[int, int], pixel_size_A: float, object_origin_A: np.ndarray
) -> np.ndarray:
    iy, ix = np.meshgrid(
        np.arange(shape[0], dtype=np.float64),
        np.arange(shape[1], dtype=np.float64),
        indexing="ij",
    )
    return np.stack([iy.ravel(), ix.ravel()], axis=1) * pixel_size_A + object_origin_A


def _check_grid(pixel_size_A: float, object_origin_A: np.ndarray) -> tuple[float, np.ndarray]:
    px = float(pixel_size_A)
    if not np.isfinite(px) or px <= 0:
        raise ValueError(f"pixel_size_A must be a positive length in Å, got {pixel_size_A!r}")
    origin = np.asarray(object_origin_A, dtype=np.float64)
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise ValueError(
            f"object_origin_A must be the finite (y, x) position in Å of object pixel (0, 0), "
            f"got {object_origin_A!r}"
        )
    return px, origin


def displacement_field_A(
    object_shape: tuple[int, int],
    pixel_size_A: float,
    object_origin_A: np.ndarray,
    positions_A: np.ndarray,
    displacement_A: np.ndarray,
    scan_shape: tuple[int, int],
) -> np.ndarray:
    """The smooth displacement field u (Å) at every object pixel: (2, H, W) = (u_y, u_x).

    Object pixel (iy, ix) is at ``object_origin_A + (iy, ix) * pixel_size_A`` (y, x) in Å.
    """
    shape = as_scan_shape(object_shape, "object_shape")
    px, origin = _check_grid(pixel_size_A, object_origin_A)
    field = _build_field(positions_A, displacement_A, scan_shape)
    return field(_pixel_centres_A(shape, px, origin)).T.reshape(2, *shape)


def deform_object(
    obj: np.ndarray,
    pixel_size_A: float,
    object_origin_A: np.ndarray,
    positions_A: np.ndarray,
    displacement_A: np.ndarray,
    scan_shape: tuple[int, int],
    *,
    boundary: Boundary = Boundary.NEAREST,
) -> np.ndarray:
    """Deform the object so the feature under ``positions_A[i]`` moves by ``displacement_A[i]``.

    ``obj``: (H, W) complex; ``positions_A``: (N, 2) (y, x) in Å, the positions *before*
    the update, in scan order for ``scan_shape`` (Ny, Nx); ``displacement_A``: (N, 2) in Å
    (``d_aff + d_lpf``, not ``d_line``).  Returns a new complex64 (H, W) array.
    """
    arr = np.asarray(obj)
    if arr.ndim != 2:
        raise ValueError(f"obj must be a 2D complex object, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("obj contains NaN or Inf; pass a finite object")
    px, origin = _check_grid(pixel_size_A, object_origin_A)
    mode = _scipy_mode(boundary)
    field = _build_field(positions_A, displacement_A, scan_shape)
    sources = field.inverse(_pixel_centres_A(arr.shape, px, origin))
    coords = ((sources - origin) / px).T
    out = np.empty(arr.shape, dtype=np.complex64)
    for part, target in ((arr.real, out.real), (arr.imag, out.imag)):
        target[...] = scipy.ndimage.map_coordinates(
            np.asarray(part, dtype=np.float64), coords, order=_SPLINE_ORDER, mode=mode
        ).reshape(arr.shape)
    return out
