"""iCGD constraints on one iteration's GD shift vectors, and the object deformation.

Every function is pure: it takes (N, 2) float64 shift vectors of (y, x) in Å in scan order
(flat index ``n = iy * Nx + ix``, x the fast axis) plus the scan geometry, and returns new
arrays.  Order in stage 2 (DESIGN §4.3): affine, then line on what affine left, then LPF on
what both left; positions move by the sum; the object is deformed by affine + LPF.
"""

from .affine import AffineComponent, affine_component, affine_field
from .bragg import BraggCutoff, bragg_cutoff_invA
from .deform import Boundary, deform_object, displacement_field_A
from .hpf import HpfMaps, HpfMethod, hpf_component, hpf_maps
from .line import line_component, piece_bounds
from .lpf import lpf_component, lpf_maps
from .noise import (
    JitterPrior,
    cramer_rao_A2,
    jitter_map_step,
    jitter_prior,
    jitter_weights,
)

__all__ = [
    "AffineComponent",
    "Boundary",
    "BraggCutoff",
    "HpfMaps",
    "HpfMethod",
    "JitterPrior",
    "affine_component",
    "affine_field",
    "bragg_cutoff_invA",
    "cramer_rao_A2",
    "deform_object",
    "displacement_field_A",
    "hpf_component",
    "hpf_maps",
    "jitter_map_step",
    "jitter_prior",
    "jitter_weights",
    "line_component",
    "lpf_component",
    "lpf_maps",
    "piece_bounds",
]
