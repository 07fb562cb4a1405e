"""The specimen: a crystal-like weak phase object, evaluated analytically anywhere.

A projected 1H-MoS2 monolayer: a hexagonal lattice (constant ``a``) with a Mo column at the cell
origin and an S2 column at ``(a1 + a2) / 3`` (``a / √3`` = 1.82 Å away for ``a`` = 3.16 Å). Each
column is a 2D Gaussian of the phase, ``φ(r) = Σ_j φ_j exp(−|r − r_j|² / 2σ²)``, and the object
is the transmission function ``exp(i φ)`` (pure phase, no absorption).

Lattice frame (before ``rotation_deg``): ``a1 = a (0, 1)``, ``a2 = a (√3/2, 1/2)`` in ``(y, x)``
Å, so rows of Mo columns run along x (the fast scan axis). The crystal is rotated by
``rotation_deg`` with :func:`icgd_core.io.positions.rotation_matrix` and translated by
``origin_A`` (the position of one Mo column).
"""

import math
from dataclasses import dataclass

import numpy as np

from icgd_core.io.positions import rotation_matrix

__all__ = ["CrystalParams", "column_positions", "phase_rad", "transmission"]

_SQRT3_2 = math.sqrt(3.0) / 2.0
# (fraction along a1, fraction along a2) of the two columns of the basis
_BASIS = ((0.0, 0.0), (1.0 / 3.0, 1.0 / 3.0))
_SPECIES = ("Mo", "S2")


@dataclass(frozen=True)
class CrystalParams:
    """The projected crystal. Lengths in Å, phases in rad, angles in degrees."""

    lattice_constant_A: float = 3.16
    """Hexagonal lattice constant ``a`` (1H-MoS2: 3.16 Å)."""
    mo_phase_rad: float = 0.55
    """Peak phase of an isolated Mo column."""
    s2_phase_rad: float = 0.35
    """Peak phase of an isolated S2 column."""
    column_sigma_A: float = 0.4
    """Gaussian width σ of each column (0.4 Å keeps the exit wave band-limited at 0.34 Å pixels)."""
    rotation_deg: float = 0.0
    """Rotation of the crystal about ``origin_A``."""
    origin_A: tuple[float, float] = (0.0, 0.0)
    """Position ``(y, x)`` of one Mo column."""
    flake_radius_A: float | None = None
    """Keep only the columns within this distance of ``origin_A`` (a flake in vacuum); none = an
    infinite crystal."""

    def __post_init__(self) -> None:
        if not self.lattice_constant_A > 0:
            raise ValueError(f"lattice_constant_A must be > 0, got {self.lattice_constant_A}")
        if not self.column_sigma_A > 0:
            raise ValueError(f"column_sigma_A must be > 0, got {self.column_sigma_A}")
        if self.flake_radius_A is not None and not self.flake_radius_A > 0:
            raise ValueError(f"flake_radius_A must be > 0 or None, got {self.flake_radius_A}")


def _lattice_to_yx(fu: np.ndarray, fv: np.ndarray, a: float) -> tuple[np.ndarray, np.ndarray]:
    """Lattice fractions ``(u, v)`` along ``(a1, a2)`` → ``(y, x)`` Å in the lattice frame."""
    return fv * (a * _SQRT3_2), (fu + 0.5 * fv) * a


def phase_rad(points_A: np.ndarray, crystal: CrystalParams) -> np.ndarray:
    """Phase ``φ`` (rad, float64) of the object at ``points_A`` (..., 2) ``(y, x)`` Å.

    Exact up to columns farther than 6σ from a point (their weight is below exp(−18)): each point
    is reduced to its unit cell and the basis columns of the neighbouring cells are summed.
    """
    a = crystal.lattice_constant_A
    sigma = crystal.column_sigma_A
    rot = rotation_matrix(crystal.rotation_deg)
    local = (np.asarray(points_A, dtype=np.float64) - np.asarray(crystal.origin_A)) @ rot
    v = local[..., 0] / (a * _SQRT3_2)
    u = local[..., 1] / a - 0.5 * v
    iu = np.floor(u)
    iv = np.floor(v)
    fu = u - iu
    fv = v - iv
    # columns excluded by this range are more than n·a·√3/2 ≥ 6σ away
    n = max(1, math.ceil(6.0 * sigma / (a * _SQRT3_2)))
    phases = (crystal.mo_phase_rad, crystal.s2_phase_rad)
    inv_two_sigma2 = 1.0 / (2.0 * sigma**2)
    total = np.zeros(local.shape[:-1], dtype=np.float64)
    for du in range(-n, n + 1):
        for dv in range(-n, n + 1):
            for (bu, bv), peak in zip(_BASIS, phases, strict=True):
                dy, dx = _lattice_to_yx(fu - du - bu, fv - dv - bv, a)
                weight = peak * np.exp(-(dy * dy + dx * dx) * inv_two_sigma2)
                if crystal.flake_radius_A is not None:
                    cy, cx = _lattice_to_yx(iu + du + bu, iv + dv + bv, a)
                    weight *= cy * cy + cx * cx <= crystal.flake_radius_A**2
                total += weight
    return total


def transmission(points_A: np.ndarray, crystal: CrystalParams) -> np.ndarray:
    """Transmission function ``exp(i φ)`` (complex128) at ``points_A`` (..., 2) Å."""
    wave: np.ndarray = np.exp(1j * phase_rad(points_A, crystal))
    return wave


def column_positions(
    crystal: CrystalParams, lo_A: tuple[float, float], hi_A: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """The ideal atom columns inside the box ``[lo_A, hi_A]`` (y, x) Å.

    Returns positions ``(M, 2)`` float64 ``(y, x)`` Å and species ``(M,)`` (``"Mo"`` or
    ``"S2"``), for precision analyses against the ground truth.
    """
    a = crystal.lattice_constant_A
    rot = rotation_matrix(crystal.rotation_deg)
    corners = np.array(
        [[lo_A[0], lo_A[1]], [lo_A[0], hi_A[1]], [hi_A[0], lo_A[1]], [hi_A[0], hi_A[1]]]
    )
    local = (corners - np.asarray(crystal.origin_A)) @ rot
    v = local[:, 0] / (a * _SQRT3_2)
    u = local[:, 1] / a - 0.5 * v
    us = np.arange(math.floor(u.min()) - 1, math.ceil(u.max()) + 2)
    vs = np.arange(math.floor(v.min()) - 1, math.ceil(v.max()) + 2)
    uu, vv = np.meshgrid(us, vs, indexing="ij")
    positions, species = [], []
    for (bu, bv), name in zip(_BASIS, _SPECIES, strict=True):
        y, x = _lattice_to_yx(uu.ravel() + bu, vv.ravel() + bv, a)
        keep = np.ones(y.shape, dtype=bool)
        if crystal.flake_radius_A is not None:
            keep = y * y + x * x <= crystal.flake_radius_A**2
        xy = np.stack([y[keep], x[keep]], axis=1) @ rot.T + np.asarray(crystal.origin_A)
        positions.append(xy)
        species.extend([name] * len(xy))
    pos = np.concatenate(positions)
    species_arr = np.asarray(species)
    inside = np.all((pos >= np.asarray(lo_A)) & (pos <= np.asarray(hi_A)), axis=1)
    return pos[inside], species_arr[inside]
