"""Simulated 4D-STEM datasets with known scan-position errors (the tests' ground truth)."""

from icgd_core.simulate.errors import (
    ErrorCase,
    LineErrors,
    ScanErrorParams,
    ScanErrors,
    affine_matrix,
    gaussian_displacement,
    line_errors,
    scan_errors,
)
from icgd_core.simulate.lattice import CrystalParams, column_positions, phase_rad, transmission
from icgd_core.simulate.patterns import (
    Simulation,
    SimulationParams,
    diffraction_patterns,
    simulate,
)

__all__ = [
    "CrystalParams",
    "ErrorCase",
    "LineErrors",
    "ScanErrorParams",
    "ScanErrors",
    "Simulation",
    "SimulationParams",
    "affine_matrix",
    "column_positions",
    "diffraction_patterns",
    "gaussian_displacement",
    "line_errors",
    "phase_rad",
    "scan_errors",
    "simulate",
    "transmission",
]
