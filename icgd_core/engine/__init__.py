"""The batched ePIE engine with the conventional GD position update (DESIGN.md §4.1–4.2).

Two update modes (``engine.update``): ``sequential`` (ePIE, CPU) and ``simultaneous``
(mini-batches, one code for NumPy and CuPy through the array-module dispatch of
:mod:`.arrays`; ``engine.device = "gpu"``).
"""

from ._simultaneous import REGULARISATION
from .arrays import GPU_EXTRA, ArrayModule, array_module, gpu_unavailable_reason
from .batches import make_batches, windows_disjoint
from .epie import EpiePlan, IterationResult, epie_iteration
from .gradient import gd_step, gradient_terms, measured_fraction
from .grid import HALO_PX, ObjectGrid, Windows, check_inside, object_grid, windows
from .metrics import fourier_error, phase_correlation, remove_plane, scan_mask
from .probe_phase import keep_quadratic_phase
from .state import EngineState, ensure_margin, initial_object, initial_state
from .upsampling import UpsampleDecision, beyond_edge_counts, choose_upsample

__all__ = [
    "GPU_EXTRA",
    "HALO_PX",
    "REGULARISATION",
    "ArrayModule",
    "EngineState",
    "EpiePlan",
    "IterationResult",
    "ObjectGrid",
    "UpsampleDecision",
    "Windows",
    "array_module",
    "beyond_edge_counts",
    "check_inside",
    "choose_upsample",
    "ensure_margin",
    "epie_iteration",
    "fourier_error",
    "gd_step",
    "gpu_unavailable_reason",
    "gradient_terms",
    "initial_object",
    "initial_state",
    "keep_quadratic_phase",
    "make_batches",
    "measured_fraction",
    "object_grid",
    "phase_correlation",
    "remove_plane",
    "scan_mask",
    "windows",
    "windows_disjoint",
]
