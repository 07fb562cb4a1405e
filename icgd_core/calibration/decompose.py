"""A 2×2 scan affine ↔ (scale, asymmetry, rotation, shear), PtychoShelves / PtyRAD convention.

Convention (PtychoShelves ``+math/compose_affine_matrix.m`` and ``decompose_affine_matrix.m``;
PtyRAD's ``compose_affine_matrix``, "adapted from PtychoShelves", and pty-chi's
``ptychi.utils.compose_affine_matrix`` build the same product)::

    M = A1 @ A2 @ A3 @ A4
    A1 = [[scale, 0], [0, scale]]
    A2 = [[1 + asymmetry/2, 0], [0, 1 - asymmetry/2]]
    A3 = [[cos θ, sin θ], [-sin θ, cos θ]]            θ = rotation_deg
    A4 = [[1, 0], [tan φ, 1]]                          φ = shear_deg

and ``M`` acts on row vectors of centred ``(y, x)`` positions from the right, as PtyRAD
applies its ``scan_affine`` (``initialization.py``: ``pos = pos - pos.mean(0);
pos = pos @ compose_affine_matrix(scale, asymmetry, rotation, shear)``). So
``(y', x') = (y, x) @ M``; the parameters found here can be given to PtyRAD's
``scan_affine`` to apply the same transformation.

PtychoShelves decomposes by a least-squares fit started at (1, 0, 0, 0); here the
decomposition is closed-form and exact. Writing ``D = A1 A2 = diag(d1, d2)``, the second
column of ``D⁻¹ M`` is the unit vector ``(sin θ, cos θ)`` and ``det M = d1 d2``, so
``p = d1²`` solves ``M22² p² − det² p + M12² det² = 0``. Both roots reproduce ``M``; the one
with the smaller ``asymmetry² + tan²(shear)`` is taken (a scan affine is mostly rotation:
for rotations away from ±45° and ±135° this is the one PtychoShelves' fit from the identity
finds). Matrices with ``det M ≤ 0`` (a mirror: transposed or flipped detector) have no
decomposition. Nor, since ``2 |M12 M22| = d1 d2 |sin 2θ| ≤ det M``, have those with
``det M < 2 |M12 M22|``: the family folds over at θ = ±45°, ±135°, and next to the fold it
misses matrices a scan can have (a 3 % shear applied before, not after, a 45° or 135°
rotation is 2 % away from every member). :func:`fit_affine_parameters` gives the nearest
member there, as PtychoShelves' fit does; near the fold the parameters are ill-conditioned,
so keep the matrix as the result and the parameters as a summary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import scipy.optimize

__all__ = ["AffineParameters", "compose_affine", "decompose_affine", "fit_affine_parameters"]


@dataclass(frozen=True)
class AffineParameters:
    """The four PtychoShelves affine parameters (see the module docstring).

    ``scale``: isotropic factor; ``asymmetry``: ``d1/scale − d2/scale`` (> 0 stretches y, the
    first axis, relative to x); ``rotation_deg``: θ of ``A3`` in degrees; ``shear_deg``: φ of
    ``A4`` in degrees.
    """

    scale: float
    asymmetry: float
    rotation_deg: float
    shear_deg: float

    @property
    def shear(self) -> float:
        """Shear as a dimensionless factor ``tan φ`` (0.03 = 3 % shear)."""
        return math.tan(math.radians(self.shear_deg))

    def as_dict(self) -> dict[str, float]:
        """Plain floats, for JSON attributes."""
        return {
            "scale": self.scale,
            "asymmetry": self.asymmetry,
            "rotation_deg": self.rotation_deg,
            "shear_deg": self.shear_deg,
        }


def compose_affine(params: AffineParameters) -> npt.NDArray[np.float64]:
    """``M = A1 A2 A3 A4`` (2×2 float64) from the parameters."""
    theta = math.radians(params.rotation_deg)
    a1 = params.scale * np.eye(2)
    a2 = np.diag([1.0 + params.asymmetry / 2.0, 1.0 - params.asymmetry / 2.0])
    a3 = np.array([[math.cos(theta), math.sin(theta)], [-math.sin(theta), math.cos(theta)]])
    a4 = np.array([[1.0, 0.0], [math.tan(math.radians(params.shear_deg)), 1.0]])
    matrix: npt.NDArray[np.float64] = a1 @ a2 @ a3 @ a4
    return matrix


def decompose_affine(matrix: np.ndarray) -> AffineParameters:
    """The parameters with ``compose_affine(decompose_affine(M)) == M`` (to rounding).

    Raises ValueError for a non-finite or non-2×2 matrix, a mirror (``det ≤ 0``), or a matrix
    outside the family (see the module docstring).
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (2, 2) or not np.all(np.isfinite(m)):
        raise ValueError(f"matrix: expected a finite 2×2 array, got shape {m.shape}")
    det = float(np.linalg.det(m))
    if not det > 0.0:
        raise ValueError(
            f"matrix: det = {det:.3g} ≤ 0 is a mirror (transposed or flipped detector); "
            "transpose the detector axes first, then decompose"
        )
    m12, m22 = float(m[0, 1]), float(m[1, 1])
    disc = det**2 - 4.0 * (m12 * m22) ** 2
    if disc < -1e-12 * det**2:
        raise ValueError(
            "matrix: not of the form scale·asymmetry·rotation·shear (|det| < 2|M12·M22|, "
            "next to the fold at a rotation of ±45° or ±135°); use fit_affine_parameters"
        )
    if m22 == 0.0:
        roots = [m12**2]
    else:
        # The two roots of M22² p² − det² p + M12² det² = 0, written without cancellation.
        big = (det**2 + math.sqrt(max(disc, 0.0)) * det) / (2.0 * m22**2)
        roots = [big] + ([m12**2 * det**2 / (m22**2 * big)] if m12 != 0.0 else [])
    candidates = [_parameters_for_root(m, det, p) for p in roots if p > 0.0 and det / p < math.inf]
    return min(candidates, key=lambda c: c.asymmetry**2 + c.shear**2)


def _parameters_for_root(m: np.ndarray, det: float, p: float) -> AffineParameters:
    d1 = math.sqrt(p)
    d2 = det / d1
    theta = math.atan2(m[0, 1] / d1, m[1, 1] / d2)
    tan_shear = (m[0, 0] / d1) * math.sin(theta) + (m[1, 0] / d2) * math.cos(theta)
    scale = 0.5 * (d1 + d2)
    return AffineParameters(
        scale=scale,
        asymmetry=(d1 - d2) / scale,
        rotation_deg=math.degrees(theta),
        shear_deg=math.degrees(math.atan(tan_shear)),
    )


def fit_affine_parameters(matrix: np.ndarray) -> AffineParameters:
    """The parameters whose matrix is nearest ``M`` (Frobenius); exact where one exists.

    Raises ValueError for a mirror (``det ≤ 0``) or a non-finite matrix.
    """
    try:
        return decompose_affine(matrix)
    except ValueError:
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (2, 2) or not np.all(np.isfinite(m)) or not np.linalg.det(m) > 0:
            raise
    # Start from the rotation of the polar decomposition M = U P (U a rotation).
    u, _, vt = np.linalg.svd(m)
    rotation = u @ vt
    start = [
        math.sqrt(np.linalg.det(m)),
        0.0,
        math.degrees(math.atan2(rotation[0, 1], rotation[0, 0])),
        0.0,
    ]

    def residual(x: np.ndarray) -> np.ndarray:
        return (compose_affine(AffineParameters(*x)) - m).ravel()

    fit = scipy.optimize.least_squares(residual, start, x_scale=[1.0, 0.1, 10.0, 10.0])
    scale, asymmetry, rotation_deg, shear_deg = (float(v) for v in fit.x)
    return AffineParameters(scale, asymmetry, (rotation_deg + 180.0) % 360.0 - 180.0, shear_deg)
