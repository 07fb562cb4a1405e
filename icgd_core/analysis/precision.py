"""Precision of atom-column positions in a reconstructed phase (DESIGN §4.7, paper Fig. 8).

Pipeline of :func:`precision_analysis`:

1. :func:`find_column_guesses` — local maxima of the phase above a threshold, at least
   ``min_separation_A`` apart (pixel accuracy), so no atomic model is needed.
2. :func:`fit_columns` — each guess refined by a least-squares fit of a 2D Gaussian plus a
   constant inside a circular window. The fitted Gaussians of the neighbours are then
   subtracted and every column refitted (``neighbour_passes`` times): the tails of columns
   1.8 Å apart overlap, and this turns the independent fits into the joint fit of a sum of
   Gaussians, exact for an image that is one.
3. :func:`classify_species` — the species by fitted peak amplitude: the bond graph of the
   honeycomb is split into its two sublattices and the brighter one takes the first label
   (Mo: 0.55 rad against 0.35 rad for S2 in the simulated phase object; in multislice data
   the two are within ~10 %, too close to split column by column).
4. :func:`bond_statistics` — distances and bond angles between the two species of ``pair``.
   For 1H-MoS2 the projected Mo–S2 distance is ``a/√3`` (1.8244 Å for ``a`` = 3.16 Å) and the
   S2–Mo–S2 angles are 120°.
5. :func:`lattice_displacements` — the ideal lattice (two basis vectors, an origin and one
   offset per species) fitted by linear least squares to every column, and each column's
   displacement from it.

Positions are ``(y, x)`` Å in the frame of ``origin_A``, the position of image pixel
``(0, 0)``; pixel ``(iy, ix)`` sits at ``origin_A + (iy, ix) * pixel_size_A``.
"""

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from icgd_core._arrays import readonly
from icgd_core.analysis._checks import check_frame, check_phase, check_positions
from icgd_core.analysis.bonds import bond_statistics, classify_species
from icgd_core.analysis.columns import ColumnFitOptions, find_column_guesses, fit_columns
from icgd_core.analysis.lattice import lattice_displacements

__all__ = ["PrecisionOptions", "PrecisionReport", "precision_analysis"]


@dataclass(frozen=True)
class PrecisionOptions:
    """Settings of :func:`precision_analysis`; MoS2 defaults. Lengths in Å."""

    fit: ColumnFitOptions = field(default_factory=ColumnFitOptions)
    """How each column is fitted."""
    min_separation_A: float = 1.2
    """Closest two guesses may be (MoS2 columns are 1.82 Å apart)."""
    threshold_fraction: float = 0.3
    """A guess must exceed ``min + fraction·(max − min)`` of the phase."""
    pair: tuple[str, str] = ("Mo", "S2")
    """Species labels, brighter first; bonds run from the first to the second."""
    max_bond_A: float = 2.5
    """Longest bond counted (MoS2: nearest Mo–S2 1.82 Å, next 3.65 Å)."""
    region_lo_A: tuple[float, float] | None = None
    """Lower ``(y, x)`` corner of the analysed box; none = the whole image."""
    region_hi_A: tuple[float, float] | None = None
    """Upper ``(y, x)`` corner of the analysed box; none = the whole image."""

    def __post_init__(self) -> None:
        for name in ("min_separation_A", "max_bond_A"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"PrecisionOptions.{name} must be a finite length > 0 Å, "
                                 f"got {value}")
        if not 0 <= self.threshold_fraction < 1:
            raise ValueError(f"PrecisionOptions.threshold_fraction must be in [0, 1), "
                             f"got {self.threshold_fraction}")
        if len(self.pair) != 2 or self.pair[0] == self.pair[1]:
            raise ValueError(f"PrecisionOptions.pair must be two different labels, "
                             f"got {self.pair}")
        if (self.region_lo_A is None) != (self.region_hi_A is None):
            raise ValueError("PrecisionOptions.region_lo_A and region_hi_A must be given "
                             "together (or neither)")
        lo_A, hi_A = self.region_lo_A, self.region_hi_A
        if lo_A is not None and hi_A is not None and not all(
            lo < hi for lo, hi in zip(lo_A, hi_A, strict=True)
        ):
            raise ValueError(f"PrecisionOptions.region_lo_A {self.region_lo_A} must be below "
                             f"region_hi_A {self.region_hi_A} on both axes")


@dataclass(frozen=True)
class PrecisionReport:
    """What a precision analysis measured. Arrays are read-only."""

    pair: tuple[str, str]
    n_columns: int
    """Columns fitted successfully inside the region."""
    n_flagged: int
    """Columns inside the region whose fit was rejected."""
    species_counts: tuple[tuple[str, int], ...]
    n_bonds: int
    distance_mean_pm: float
    """Mean ``pair`` distance, pm (MoS2: a/√3 = 182.44 pm)."""
    distance_std_pm: float
    n_angles: int
    angle_mean_deg: float
    angle_std_deg: float
    displacement_rms_pm: float
    """RMS displacement of the columns from the fitted ideal lattice, pm."""
    lattice_basis_A: tuple[tuple[float, float], tuple[float, float]]
    positions_A: np.ndarray
    """float64 ``(M, 2)`` fitted positions of the successful columns."""
    labels: np.ndarray
    """str ``(M,)`` species of each column."""
    amplitudes_rad: np.ndarray
    displacements_A: np.ndarray
    distances_A: np.ndarray
    angles_deg: np.ndarray

    def as_dict(self, *, include_arrays: bool = False) -> dict[str, Any]:
        """The numbers as JSON-ready Python types; arrays as lists when asked."""
        out: dict[str, Any] = {}
        for key, value in asdict(self).items():
            if isinstance(value, np.ndarray):
                if include_arrays:
                    out[key] = value.tolist()
            elif key == "species_counts":
                out[key] = dict(value)
            else:
                out[key] = value
        return out


# -- entry point -----------------------------------------------------------------------------


def precision_analysis(
    phase: npt.ArrayLike,
    pixel_size_A: float,
    origin_A: npt.ArrayLike,
    *,
    guesses_A: npt.ArrayLike | None = None,
    options: PrecisionOptions | None = None,
) -> PrecisionReport:
    """Find, fit and classify the columns of ``phase`` (rad); measure bonds and lattice order.

    ``guesses_A`` (e.g. an atomic model) replaces the peak search. Every column of the image is
    fitted (so that each has its neighbours' tails removed); only the successful fits inside the
    options' region are measured.
    """
    options = PrecisionOptions() if options is None else options
    phase = check_phase(phase)
    pixel, origin = check_frame(pixel_size_A, origin_A)
    if guesses_A is None:
        guesses = find_column_guesses(phase, pixel, origin, options.min_separation_A,
                                      threshold_fraction=options.threshold_fraction)
    else:
        guesses = check_positions(guesses_A, "guesses_A")
    fit = fit_columns(phase, pixel, origin, guesses, options=options.fit)
    inside = np.ones(len(guesses), dtype=bool)
    if options.region_lo_A is not None:
        lo, hi = np.asarray(options.region_lo_A), np.asarray(options.region_hi_A)
        inside = np.all((guesses >= lo) & (guesses <= hi), axis=1)
    use = fit.ok & inside
    n_ok = int(np.count_nonzero(use))
    if n_ok < 6:
        raise ValueError(f"only {n_ok} of {int(inside.sum())} columns in the region were fitted "
                         "(need ≥ 6): enlarge the region, lower threshold_fraction or check "
                         "pixel_size_A")
    positions = fit.positions_A[use]
    amplitudes = fit.amplitudes_rad[use]
    labels = classify_species(amplitudes, options.pair, positions_A=positions,
                              max_bond_A=options.max_bond_A)
    bonds = bond_statistics(positions, labels, pair=options.pair,
                            max_distance_A=options.max_bond_A)
    lattice = lattice_displacements(positions, labels, reference=options.pair[0])
    names, counts = np.unique(labels, return_counts=True)
    return PrecisionReport(
        pair=(options.pair[0], options.pair[1]),
        n_columns=n_ok,
        n_flagged=int(inside.sum()) - n_ok,
        species_counts=tuple((str(s), int(c)) for s, c in zip(names, counts, strict=True)),
        n_bonds=len(bonds.distances_A),
        distance_mean_pm=100.0 * bonds.distance_mean_A,
        distance_std_pm=100.0 * bonds.distance_std_A,
        n_angles=len(bonds.angles_deg),
        angle_mean_deg=bonds.angle_mean_deg,
        angle_std_deg=bonds.angle_std_deg,
        displacement_rms_pm=100.0 * lattice.rms_A,
        lattice_basis_A=(
            (float(lattice.basis_A[0, 0]), float(lattice.basis_A[0, 1])),
            (float(lattice.basis_A[1, 0]), float(lattice.basis_A[1, 1])),
        ),
        positions_A=readonly(positions, copy=True),
        labels=readonly(labels, copy=True),
        amplitudes_rad=readonly(amplitudes, copy=True),
        displacements_A=readonly(lattice.displacements_A, copy=True),
        distances_A=readonly(bonds.distances_A, copy=True),
        angles_deg=readonly(bonds.angles_deg, copy=True),
    )
