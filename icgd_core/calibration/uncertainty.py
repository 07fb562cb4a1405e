"""How well the data determine the calibrated affine: a block bootstrap of the Jacobian fit.

The rows of the Jacobian equations (:func:`.jacobian.jacobian_rows`) are not independent: the
CoM maps are smoothed over a scan step and differentiated spectrally, and scan noise or a
flagged row spoils a neighbourhood, not one point. So the bootstrap resamples square *tiles*
of ``tile_steps × tile_steps`` scan points (larger than that correlation length) with
replacement, refits ``B`` on each resample with the same robust fit (reweighting included:
holding the full fit's Tukey weights fixed instead made the spread ~10× too small against the
true error on jittered scans, the weights carry much of the sensitivity), and turns each
replicate into a matrix exactly as the estimate was (``to_matrix``). The spread is measured as
the RMS *deviation from the estimate* (not from the replicates' mean), so a fit that a resample
pulls away from the estimate counts too.

The spread is reported in the calibrated frame, ``M⁻¹ M* = I + δ`` (row vectors: the replicate
``M*`` moves a calibrated offset ``v`` to ``v (I + δ)``), which is defined at every rotation,
unlike the PtychoShelves parameters next to their fold (:mod:`.decompose`): rotation
``(δ_yx − δ_xy) / 2``, stretches ``δ_yy`` and ``δ_xx``, shear ``δ_yx + δ_xy`` (dimensionless,
0.01 = 1 %), and the RMS displacement of the scan points between replicate and estimate (Å).

Checked against the truth on 16 simulated 32 × 32 MoS2 scans (0.1 Å jitter at 1e5 e/Å²; a 2°
rotation at 1e5 e/Å²; the noise-free mixture of every error class; no error at 1e5 e/Å²; four
seeds each): the error of the estimate over this spread had an RMS of 1.1 (rotation), 0.9
(stretch) and 0.8 (shear), and a maximum of 2.5, which the coverage factor of
:mod:`.calibrate` (3) allows for.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from icgd_core.calibration.jacobian import robust_null_vectors

__all__ = ["AffineUncertainty", "affine_spread", "bootstrap_inverse"]


@dataclass(frozen=True)
class AffineUncertainty:
    """RMS deviation of bootstrap replicates from the estimate, in the calibrated frame.

    ``rotation_deg``: rotation, degrees; ``stretch_y``, ``stretch_x``: stretch of each axis
    (0.01 = 1 %); ``shear``: engineering shear (0.01 = 1 %); ``position_rms_A``: RMS
    displacement of the scan points, Å; ``n_replicates``: replicates that gave an affine;
    ``n_tiles``: the tiles resampled; ``failed_fraction``: replicates that gave none (a
    mirror or a singular fit: the data do not pin ``B`` down). Infinite when none worked.
    """

    rotation_deg: float
    stretch_y: float
    stretch_x: float
    shear: float
    position_rms_A: float
    n_replicates: int
    n_tiles: int
    failed_fraction: float

    @property
    def linear(self) -> float:
        """The largest of the stretch and shear spreads (dimensionless)."""
        return max(self.stretch_y, self.stretch_x, self.shear)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (non-finite values as none), percentages for stretch and shear."""

        def finite(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        return {
            "rotation_deg": finite(self.rotation_deg),
            "stretch_y_percent": finite(100.0 * self.stretch_y),
            "stretch_x_percent": finite(100.0 * self.stretch_x),
            "shear_percent": finite(100.0 * self.shear),
            "position_rms_A": finite(self.position_rms_A),
            "n_replicates": int(self.n_replicates),
            "n_tiles": int(self.n_tiles),
            "failed_fraction": float(self.failed_fraction),
        }


def _tiles(ny: int, nx: int, tile_steps: int) -> np.ndarray:
    """Tile index ``(Ny·Nx,)`` of each scan point (row-major tiles of ``tile_steps``)."""
    ty = np.arange(ny) // tile_steps
    tx = np.arange(nx) // tile_steps
    return (ty[:, None] * (int(tx[-1]) + 1) + tx[None, :]).ravel()


def bootstrap_inverse(
    rows: np.ndarray,
    estimate: np.ndarray,
    rng: np.random.Generator,
    *,
    replicates: int,
    tile_steps: int,
) -> tuple[list[np.ndarray], int]:
    """Replicates of ``B`` (unit Frobenius norm, the sign of ``estimate``) and the tile count.

    ``rows``: ``(Ny, Nx, 4)`` equations on the scan grid; ``estimate``: the fitted ``B``.
    Each replicate draws the tiles with replacement and refits with the robust fit.
    """
    grid = np.asarray(rows, dtype=np.float64)
    ny, nx = grid.shape[:2]
    tile = _tiles(ny, nx, tile_steps)
    n_tiles = int(tile.max()) + 1
    draws = rng.integers(0, n_tiles, size=(replicates, n_tiles))
    per_tile = np.stack([np.bincount(d, minlength=n_tiles) for d in draws])
    fits = robust_null_vectors(grid.reshape(-1, 4), per_tile[:, tile])
    signs = np.where(np.sum(fits * estimate, axis=(1, 2)) >= 0, 1.0, -1.0)
    return list(fits * signs[:, None, None]), n_tiles


def affine_spread(
    matrix: np.ndarray,
    replicates: list[np.ndarray],
    to_matrix: Callable[[np.ndarray], np.ndarray | None],
    offsets_A: np.ndarray,
    *,
    n_tiles: int,
    n_requested: int,
) -> AffineUncertainty:
    """The :class:`AffineUncertainty` of ``matrix`` from replicates of ``B``.

    ``to_matrix`` maps a replicate ``B`` to its calibrated matrix, or none when it gives no
    valid affine (a mirror); ``offsets_A``: ``(N, 2)`` nominal offsets from the scan centre.
    """
    m = np.asarray(matrix, dtype=np.float64)
    m_inv = np.linalg.inv(m)
    u = np.asarray(offsets_A, dtype=np.float64)
    second_moment = u.T @ u / len(u)  # mean |u D|² = Σ D ∘ (S D), S the offsets' 2nd moment
    deltas, moves = [], []
    for b in replicates:
        mr = to_matrix(b)
        if mr is None:
            continue
        deltas.append(m_inv @ mr - np.eye(2))
        moves.append(float(np.sum((mr - m) * (second_moment @ (mr - m)))))
    failed = 1.0 - len(deltas) / max(1, n_requested)
    if not deltas:
        inf = math.inf
        return AffineUncertainty(inf, inf, inf, inf, inf, 0, n_tiles, failed)
    d = np.asarray(deltas)

    def rms(v: np.ndarray) -> float:
        return math.sqrt(float(np.mean(v**2)))

    return AffineUncertainty(
        rotation_deg=math.degrees(rms(0.5 * (d[:, 0, 1] - d[:, 1, 0]))),
        stretch_y=rms(d[:, 0, 0]),
        stretch_x=rms(d[:, 1, 1]),
        shear=rms(d[:, 0, 1] + d[:, 1, 0]),
        position_rms_A=math.sqrt(float(np.mean(moves))),
        n_replicates=len(deltas),
        n_tiles=n_tiles,
        failed_fraction=failed,
    )
