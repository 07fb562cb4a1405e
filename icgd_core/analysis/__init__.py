"""Analyses of reconstructions: the precision of atom-column positions (DESIGN §4.7: columns
found and fitted in :mod:`.columns`, species and bonds in :mod:`.bonds`, the ideal lattice in
:mod:`.lattice`, the pipeline in :mod:`.precision`) and the Cramér–Rao bounds of the scan
positions (:mod:`.fisher`)."""

from icgd_core.analysis.bonds import BondStatistics, bond_statistics, classify_species
from icgd_core.analysis.columns import (
    ColumnFit,
    ColumnFitOptions,
    find_column_guesses,
    fit_columns,
    weak_phase_rad,
)
from icgd_core.analysis.fisher import (
    AffineBound,
    ScanBound,
    affine_bound,
    affine_fisher,
    counts_and_derivatives,
    dose_scale,
    expected_counts,
    position_crb,
    position_fisher,
    rms_position_bound_A,
    scan_bound,
)
from icgd_core.analysis.lattice import LatticeFit, lattice_displacements
from icgd_core.analysis.precision import PrecisionOptions, PrecisionReport, precision_analysis

__all__ = [
    "AffineBound",
    "BondStatistics",
    "ColumnFit",
    "ColumnFitOptions",
    "LatticeFit",
    "PrecisionOptions",
    "PrecisionReport",
    "ScanBound",
    "affine_bound",
    "affine_fisher",
    "bond_statistics",
    "classify_species",
    "counts_and_derivatives",
    "dose_scale",
    "expected_counts",
    "find_column_guesses",
    "fit_columns",
    "lattice_displacements",
    "position_crb",
    "position_fisher",
    "precision_analysis",
    "rms_position_bound_A",
    "scan_bound",
    "weak_phase_rad",
]
