"""The ideal lattice ``r = origin + n·basis + offset[species]`` fitted to the columns by
linear least squares, and each column's displacement from it (paper Fig. 8)."""

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from icgd_core.analysis._checks import check_labels, check_positions

__all__ = ["LatticeFit", "lattice_displacements"]


@dataclass(frozen=True)
class LatticeFit:
    """The ideal lattice ``r = origin + n·basis + offset[species]`` and the departures from it."""

    origin_A: np.ndarray
    """float64 ``(2,)`` position of the reference column of cell ``(0, 0)``."""
    basis_A: np.ndarray
    """float64 ``(2, 2)``: rows are the basis vectors ``b1, b2`` ``(y, x)`` Å."""
    offsets_A: dict[str, np.ndarray]
    """Offset ``(2,)`` of each species from the reference species (zero for it)."""
    indices: np.ndarray
    """int64 ``(M, 2)`` cell indices ``n`` of each column."""
    displacements_A: np.ndarray
    """float64 ``(M, 2)`` position minus ideal position."""
    rms_A: float
    """RMS length of the displacements."""



def _initial_basis(reference: np.ndarray) -> np.ndarray:
    """Two shortest non-parallel lattice vectors, each averaged over its parallel copies."""
    diff = reference[None, :, :] - reference[:, None, :]
    length = np.hypot(diff[..., 0], diff[..., 1])
    np.fill_diagonal(length, np.inf)
    nearest = float(np.median(length.min(axis=1)))
    candidates = diff[length < 1.25 * nearest]
    cos_parallel = math.cos(math.radians(15.0))
    basis = []
    for _ in range(2):
        if len(candidates) == 0:
            raise ValueError("the reference columns do not span two lattice directions: "
                             "analyse a larger region")
        v0 = candidates[0]
        cos = (candidates @ v0) / (np.hypot(*candidates.T) * np.hypot(*v0))
        parallel = np.abs(cos) > cos_parallel
        basis.append(np.mean(candidates[parallel] * np.sign(cos[parallel])[:, None], axis=0))
        candidates = candidates[~parallel]
    return np.array(basis)


def lattice_displacements(
    positions_A: npt.ArrayLike, labels: npt.ArrayLike, *, reference: str | None = None
) -> LatticeFit:
    """Fit ``r = origin + n·basis + offset[species]`` to all columns; return the departures.

    The basis starts from the shortest vectors between ``reference`` columns (default: the most
    common label); each column gets the cell index that rounds its coordinates in that basis,
    and origin, basis and offsets follow by linear least squares (twice, re-indexing between).
    """
    positions = check_positions(positions_A, "positions_A")
    labels = check_labels(labels, len(positions))
    species, counts = np.unique(labels, return_counts=True)
    if reference is None:
        reference = str(species[np.argmax(counts)])
    ref = labels == reference
    if np.count_nonzero(ref) < 3:
        raise ValueError(f"lattice_displacements needs ≥ 3 columns of the reference species "
                         f"{reference!r}, got {int(np.count_nonzero(ref))}: analyse a larger "
                         "region or pick another reference")
    others = [str(s) for s in species if s != reference]
    n_params = 6 + 2 * len(others)
    if 2 * len(positions) <= n_params:
        raise ValueError(f"lattice_displacements needs more than {n_params // 2} columns for "
                         f"{len(species)} species, got {len(positions)}")
    basis = _initial_basis(positions[ref])
    origin = positions[np.flatnonzero(ref)[0]]
    offsets: dict[str, np.ndarray] = {reference: np.zeros(2)}
    for _ in range(2):
        frac = np.linalg.solve(basis.T, (positions - origin).T).T
        shift = np.zeros_like(frac)
        for s in others:
            mine = labels == s
            # circular mean of the fractional coordinates: the species' offset in the cell
            mean = np.angle(np.mean(np.exp(2j * np.pi * frac[mine]), axis=0)) / (2 * np.pi)
            shift[mine] = mean
        indices = np.rint(frac - shift).astype(np.int64)
        design = np.zeros((len(positions), 2, n_params))
        design[:, 0, 0] = design[:, 1, 1] = 1.0
        for axis in range(2):
            design[:, axis, 2 + axis] = indices[:, 0]
            design[:, axis, 4 + axis] = indices[:, 1]
        for k, s in enumerate(others):
            mine = labels == s
            design[mine, 0, 6 + 2 * k] = design[mine, 1, 7 + 2 * k] = 1.0
        solution, *_ = np.linalg.lstsq(design.reshape(-1, n_params), positions.ravel(),
                                       rcond=None)
        origin = solution[:2]
        basis = np.array([solution[2:4], solution[4:6]])
        offsets = {reference: np.zeros(2)}
        offsets.update({s: solution[6 + 2 * k: 8 + 2 * k] for k, s in enumerate(others)})
    displacements = positions - (design.reshape(-1, n_params) @ solution).reshape(-1, 2)
    return LatticeFit(
        origin_A=origin,
        basis_A=basis,
        offsets_A=offsets,
        indices=indices,
        displacements_A=displacements,
        rms_A=float(np.sqrt(np.mean(np.sum(displacements**2, axis=1)))),
    )
