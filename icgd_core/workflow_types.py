"""Records exchanged by the workflow: stages, progress reports, results, the stop signal."""

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

__all__ = ["ProgressReport", "ReconstructionResult", "ReconstructionStopped", "Stage"]


class Stage(StrEnum):
    """The stages of the iCGD workflow (paper Fig. 7), in order."""

    CALIBRATION = "calibration"
    STAGE1 = "stage1"
    STAGE2 = "stage2"
    STAGE3 = "stage3"
    STAGE4 = "stage4"

    @property
    def title(self) -> str:
        """A human-readable name for progress displays."""
        return _TITLES[self]

    def title_in(self, mode: str) -> str:
        """The title in a run of `mode` (``icgd``, ``gd``, ``none``): stages 2 and 3 of the
        comparison modes say what runs there instead."""
        return _COMPARISON_TITLES.get((str(mode), self), self.title)


_TITLES = {
    Stage.CALIBRATION: "geometric calibration",
    Stage.STAGE1: "stage 1: ePIE, positions fixed",
    Stage.STAGE2: "stage 2: constrained GD",
    Stage.STAGE3: "stage 3: plain GD for HPF",
    Stage.STAGE4: "stage 4: refinement",
}
_COMPARISON_TITLES = {
    ("gd", Stage.STAGE2): "stage 2: plain GD",
    ("gd", Stage.STAGE3): "stage 3: plain GD",
    ("none", Stage.STAGE2): "stage 2: ePIE, positions fixed",
    ("none", Stage.STAGE3): "stage 3: ePIE, positions fixed",
}


@dataclass(frozen=True, kw_only=True)
class ProgressReport:
    """One iteration's report to the caller's callback.

    ``iteration`` is the 0-based index (over the whole run) of the iteration just done;
    ``stage_iteration`` counts the iterations done in this stage (1 to its total). The
    error is Σ(|Ψ|−√I)²/ΣI; ``position_update_rms_A`` is the RMS length of the position update
    applied in this iteration (Å).
    """

    stage: Stage
    stage_iteration: int
    stage_iterations_total: int
    iteration: int
    iterations_total: int
    error: float
    position_update_rms_A: float
    message: str | None = None
    """A decision the run took that the user should see (e.g. ``engine.upsample = auto``'s
    factor and its evidence), on the report after which it holds; none on most reports."""


@dataclass(frozen=True)
class ReconstructionResult:
    """Everything a run produces; arrays follow :mod:`icgd_core.conventions`."""

    object: np.ndarray
    probe: np.ndarray
    object_origin_A: np.ndarray
    pixel_size_A: float
    positions_nominal_A: np.ndarray
    positions_calibrated_A: np.ndarray
    positions_final_A: np.ndarray
    positions_history: dict[str, np.ndarray]
    shifts: dict[str, np.ndarray]
    error: tuple[float, ...]
    position_update_rms_A: tuple[float, ...]
    calibration: dict[str, Any] | None
    k_cut_invA: float | None
    config_json: str
    completed: bool
    stage: str
    iteration: int
    timings_s: dict[str, float] = field(default_factory=dict)
    upsample: dict[str, Any] | None = None
    """The ``engine.upsample`` factor run and its evidence
    (:meth:`icgd_core.engine.UpsampleDecision.as_dict`)."""


class ReconstructionStopped(Exception):
    """The callback stopped the run; ``partial`` holds the result so far, ``cause`` why."""

    def __init__(self, partial: ReconstructionResult, cause: BaseException):
        super().__init__(f"reconstruction stopped at iteration {partial.iteration}: {cause!r}")
        self.partial = partial
        self.cause = cause
