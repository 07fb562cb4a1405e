"""Simulated 4D-STEM datasets with known scan-position errors (the tests' ground truth).

The package is callable: ``icgd_core.simulate(case, params, rng)`` is :func:`simulate` (the
package and its main function share the name, and `icgd_core`'s public face offers both as
``icgd_core.simulate``).
"""

import sys
import types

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


class _CallablePackage(types.ModuleType):
    """This package's module type: calling the package calls :func:`simulate` itself (a
    static method holding the function, so nothing wraps it)."""

    __call__ = staticmethod(simulate)


sys.modules[__name__].__class__ = _CallablePackage
