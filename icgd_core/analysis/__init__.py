"""Analyses of reconstructions: the precision of atom-column positions (DESIGN §4.7)."""

from icgd_core.analysis.precision import (
    BondStatistics,
    ColumnFit,
    ColumnFitOptions,
    LatticeFit,
    PrecisionOptions,
    PrecisionReport,
    bond_statistics,
    classify_species,
    find_column_guesses,
    fit_columns,
    lattice_displacements,
    precision_analysis,
    weak_phase_rad,
)

__all__ = [
    "BondStatistics",
    "ColumnFit",
    "ColumnFitOptions",
    "LatticeFit",
    "PrecisionOptions",
    "PrecisionReport",
    "bond_statistics",
    "classify_species",
    "find_column_guesses",
    "fit_columns",
    "lattice_displacements",
    "precision_analysis",
    "weak_phase_rad",
]
