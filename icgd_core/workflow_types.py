"""Records exchanged by the workflow: stages, progress reports, the run log, results, the stop
signal."""

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any

import numpy as np

__all__ = ["ProgressReport", "ReconstructionResult", "ReconstructionStopped", "RunLog", "Stage"]


class Stage(StrEnum):
    """The stages of the iCGD workflow (paper Fig. 7), in order."""

    CALIBRATION = "calibration"
    STAGE1 = "stage1"
    STAGE2 = "stage2"
    STAGE3 = "stage3"
    STAGE4 = "stage4"

    @property
    def display_title(self) -> str:
        """A human-readable name for progress displays (not ``title``: that is ``str``'s)."""
        return _TITLES[self]

    def title_in(self, mode: str) -> str:
        """The title in a run of `mode` (``icgd``, ``gd``, ``none``): stages 2 and 3 of the
        comparison modes say what runs there instead."""
        return _COMPARISON_TITLES.get((str(mode), self), self.display_title)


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
class RunLog:
    """What a run has recorded so far, shared by checkpoints and results.

    ``error`` (Σ(|Ψ|−√I)²/ΣI) and ``position_update_rms_A`` (Å): one entry per iteration
    done; ``shifts``: the accumulated ``(N, 2)`` shifts of each constraint class, Å;
    ``positions_history``: the positions at the end of each stage done, Å; ``stage_ends``: the
    global iteration at which each stage done ended (its realised boundary; under
    ``schedule.stopping = converged`` maybe before its count); ``stopped_early``: for each stage
    that ended before its count, why (the measured value against its threshold);
    ``timings_s``: seconds spent per stage. Under ``converged``, the current stage's convergence
    blocks (:func:`~icgd_core.workflow_stages.track_convergence`): ``mark_iteration``, the
    iterations done when the last block ended (−1: none yet); ``mark_A``, what the stage refines
    then (``(N, 2)`` Å); ``step_A``, its net change over that block, less its mean (Å);
    ``block_rates_A``, the drift of each block since the stage's second (Å/iteration).
    Immutable (each method returns a new log and builds new arrays), so a checkpoint holds the
    run's log as it is, without a copy.
    """

    error: tuple[float, ...] = ()
    position_update_rms_A: tuple[float, ...] = ()
    shifts: dict[str, np.ndarray] = field(default_factory=dict)
    positions_history: dict[str, np.ndarray] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    stage_ends: dict[str, int] = field(default_factory=dict)
    stopped_early: dict[str, str] = field(default_factory=dict)
    mark_iteration: int = -1
    mark_A: np.ndarray | None = None
    step_A: np.ndarray | None = None
    block_rates_A: tuple[float, ...] = ()

    def recorded(self, error: float, update_rms_A: float) -> "RunLog":
        """The log with one more iteration's error and position update RMS (Å)."""
        return replace(
            self,
            error=(*self.error, error),
            position_update_rms_A=(*self.position_update_rms_A, update_rms_A),
        )

    def marked(
        self, iteration: int, tracked_A: np.ndarray, step_A: np.ndarray | None,
        block_rates_A: tuple[float, ...],
    ) -> "RunLog":
        """The log with a convergence block ending after ``iteration`` iterations at
        ``tracked_A`` after a net change ``step_A`` (``(N, 2)`` Å; arrays the caller gives up),
        and the stage's block rates so far (Å/iteration)."""
        return replace(
            self, mark_iteration=iteration, mark_A=tracked_A, step_A=step_A,
            block_rates_A=block_rates_A,
        )

    def plus_shifts(self, parts: Mapping[str, np.ndarray]) -> "RunLog":
        """The log with ``parts`` (class name → ``(N, 2)`` Å) added to their classes' shifts."""
        unknown = set(parts) - set(self.shifts)
        if unknown:
            raise KeyError(f"no shift class {sorted(unknown)} in this log")
        return replace(self, shifts={
            name: total + parts[name] if name in parts else total
            for name, total in self.shifts.items()
        })

    def with_shifts(self, parts: Mapping[str, np.ndarray]) -> "RunLog":
        """The log with the shifts of the classes in ``parts`` set to them (Å)."""
        return replace(self, shifts={**self.shifts, **parts})

    def reached(
        self, stage: str, positions_A: np.ndarray, *, end: int, early: str | None = None
    ) -> "RunLog":
        """The log with the positions (Å) at the end of ``stage``, the global iteration ``end``
        at which it ended and, if that was before its count, why (``early``)."""
        return replace(
            self,
            positions_history={**self.positions_history, stage: positions_A},
            stage_ends={**self.stage_ends, stage: end},
            stopped_early=self.stopped_early if early is None else {
                **self.stopped_early, stage: early
            },
        )

    def timed(self, stage: str, seconds: float) -> "RunLog":
        """The log with ``seconds`` more spent in ``stage``."""
        return replace(
            self, timings_s={**self.timings_s, stage: self.timings_s.get(stage, 0.0) + seconds}
        )


@dataclass(frozen=True)
class ReconstructionResult:
    """Everything a run produces; arrays follow :mod:`icgd_core.conventions`.

    The run's metrics, shifts, position history and timings are its :class:`RunLog` (``log``),
    also readable under their own names.
    """

    object: np.ndarray
    probe: np.ndarray
    object_origin_A: np.ndarray
    pixel_size_A: float
    positions_nominal_A: np.ndarray
    positions_calibrated_A: np.ndarray
    positions_final_A: np.ndarray
    log: RunLog
    calibration: dict[str, Any] | None
    k_cut_invA: float | None
    config_json: str
    completed: bool
    stage: str
    iteration: int
    upsample: dict[str, Any] | None = None
    """The ``engine.upsample`` factor run and its evidence
    (:meth:`icgd_core.engine.UpsampleDecision.as_dict`)."""

    @property
    def error(self) -> tuple[float, ...]:
        """The error per iteration (:attr:`RunLog.error`)."""
        return self.log.error

    @property
    def position_update_rms_A(self) -> tuple[float, ...]:
        """The position update's RMS per iteration, Å."""
        return self.log.position_update_rms_A

    @property
    def shifts(self) -> dict[str, np.ndarray]:
        """The accumulated shifts per constraint class, ``(N, 2)`` Å."""
        return self.log.shifts

    @property
    def positions_history(self) -> dict[str, np.ndarray]:
        """The positions at the end of each stage, ``(N, 2)`` Å."""
        return self.log.positions_history

    @property
    def timings_s(self) -> dict[str, float]:
        """Seconds spent per stage."""
        return self.log.timings_s

    @property
    def stage_ends(self) -> dict[str, int]:
        """The global iteration at which each stage done ended (:attr:`RunLog.stage_ends`)."""
        return self.log.stage_ends

    @property
    def stopped_early(self) -> dict[str, str]:
        """Why each stage that ended before its count did (:attr:`RunLog.stopped_early`)."""
        return self.log.stopped_early


class ReconstructionStopped(Exception):
    """The callback stopped the run; ``partial`` holds the result so far, ``cause`` why."""

    def __init__(self, partial: ReconstructionResult, cause: BaseException):
        super().__init__(f"reconstruction stopped at iteration {partial.iteration}: {cause!r}")
        self.partial = partial
        self.cause = cause
