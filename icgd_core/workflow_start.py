"""Before the first iteration (stage 0 of :mod:`icgd_core.workflow`): the
``engine.upsample`` decision, the dose premise, the geometric calibration and the initial state.
"""

import time
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from icgd_core.calibration import (
    CalibrationUndetermined,
    apply_to_patterns,
    apply_to_positions,
    calibrate,
)
from icgd_core.checkpoint import Checkpoint
from icgd_core.config import (
    ConfigError,
    Geometry,
    Mode,
    NoiseModel,
    PositionsConfig,
    ProbeDuringAffine,
    ReconstructionConfig,
    StepDenominator,
    check_geometry,
)
from icgd_core.engine import UpsampleDecision, choose_upsample, initial_state
from icgd_core.io import Dataset
from icgd_core.physics import depth_of_field_A
from icgd_core.workflow_stages import PositionPolicy, StageSpan, total_iterations
from icgd_core.workflow_types import ProgressReport, RunLog, Stage

__all__ = [
    "SHIFT_CLASSES",
    "Stage2Probe",
    "check_counts",
    "decide_upsample",
    "initial_checkpoint",
    "position_step",
    "rms_A",
    "stage2_probe",
    "transpose_patterns",
]

_TRANSPOSE_PATTERNS = 64
"""Patterns transposed at a time in place (one block's copy is the extra memory)."""

SHIFT_CLASSES = ("affine", "line", "lpf", "hpf", "unconstrained")
"""The per-class shift accumulators of a run (results' ``shifts/<name>``)."""


def _defocus_over_depth(config: ReconstructionConfig) -> float:
    """The experiment's ``|defocus|`` in units of the probe's depth of field ``λ / α²``: above 1
    the probe spans several columns (the upsample rule and ``affine.probe = auto`` act there)."""
    exp = config.experiment
    return abs(exp.defocus_A) / depth_of_field_A(exp.energy_eV, exp.semiangle_mrad)


class Stage2Probe(NamedTuple):
    """What ``icgd`` does with the probe while positions move (:func:`stage2_probe`)."""

    choice: ProbeDuringAffine
    """``refine``, ``hold`` or ``keep_defocus`` (``auto`` resolved)."""
    note: str | None
    """For the progress report at stage 2's start; none when the probe is simply refined."""
    free_iterations: int = 0
    """Under ``hold``: stage 2's first iterations, in which the probe is still refined
    (``affine.probe_free_iterations``)."""

    def holds(self, span: StageSpan, iteration: int) -> bool:
        """Whether ``iteration`` (global) of ``span`` leaves the probe as it is: under ``hold``,
        in stage 2 after its first ``free_iterations``."""
        return (self.choice is ProbeDuringAffine.HOLD and span.follows_affine_probe
                and iteration >= span.first + self.free_iterations)

    def keeps_defocus(self, span: StageSpan) -> bool:
        """Whether ``span`` takes each pass's change of the probe's defocus and astigmatism off
        again: under ``keep_defocus``, wherever positions move (stages 2 and 3: the degeneracy
        is with the scan's scale)."""
        return (self.choice is ProbeDuringAffine.KEEP_DEFOCUS
                and span.positions is not PositionPolicy.FIXED)


def stage2_probe(config: ReconstructionConfig, noise_model: NoiseModel) -> Stage2Probe:
    """How ``icgd`` treats the probe while positions move (``affine.probe``), ``auto`` resolved.

    ``auto`` holds the probe after stage 2's first ``affine.probe_free_iterations`` on counted
    data (``noise_model`` ``poisson``) when the defocus exceeds the probe's depth of field
    ``λ / α²``, and refines it otherwise (see :class:`~icgd_core.config.ProbeDuringAffine`).
    Outside ``icgd`` with the affine constraint and a probe step, the probe is refined as
    everywhere.
    """
    choice = config.affine.probe
    free = config.affine.probe_free_iterations
    held = _held_after(free, config.schedule.B - config.schedule.A)
    refine = Stage2Probe(ProbeDuringAffine.REFINE, None)
    if config.mode is not Mode.ICGD or not config.affine.enabled or config.engine.beta == 0:
        return refine
    if choice is ProbeDuringAffine.REFINE:
        return refine
    if choice is ProbeDuringAffine.HOLD:
        return Stage2Probe(choice, f"affine.probe = hold: {held}", free)
    if choice is ProbeDuringAffine.KEEP_DEFOCUS:
        return Stage2Probe(choice, "affine.probe = keep_defocus: the probe is refined while "
                           "positions move with its defocus and astigmatism kept")
    if choice is ProbeDuringAffine.AUTO:
        exp = config.experiment
        depth_A = depth_of_field_A(exp.energy_eV, exp.semiangle_mrad)
        if noise_model is not NoiseModel.POISSON or _defocus_over_depth(config) <= 1.0:
            return refine
        return Stage2Probe(ProbeDuringAffine.HOLD, (
            f"affine.probe = auto: {held}, because the data are counted and the "
            f"defocus ({exp.defocus_A:g} Å) exceeds the probe's depth of field ({depth_A:.0f} Å), "
            "where a change of the probe's defocus and a uniform scaling of the scan look alike "
            "and shot noise drives both"
        ), free)
    raise ValueError(f"unknown affine.probe {choice!r}")


def position_step(config: ReconstructionConfig) -> PositionsConfig:
    """The GD step the engine is given: ``positions`` with ``denominator = auto`` resolved by
    mode (``measured`` in ``icgd``, ``window`` in ``gd``, :class:`StepDenominator`)."""
    positions = config.positions
    if positions.denominator is not StepDenominator.AUTO:
        return positions
    elif config.mode is Mode.GD:
        return positions.model_copy(update={"denominator": StepDenominator.WINDOW})
    elif config.mode in (Mode.ICGD, Mode.NONE):
        return positions.model_copy(update={"denominator": StepDenominator.MEASURED})
    else:
        raise ConfigError(f"mode: unknown mode {config.mode!r}", field="mode")


def _held_after(free_iterations: int, stage2_iterations: int) -> str:
    """The progress note's account of ``hold`` after ``free_iterations`` refined ones, in a
    stage 2 of ``stage2_iterations`` (planned)."""
    if free_iterations == 0:
        return "the probe is held during stage 2"
    if free_iterations >= stage2_iterations:
        return (f"the probe is refined throughout this stage 2 of {stage2_iterations} "
                f"iterations (it is held only after affine.probe_free_iterations = "
                f"{free_iterations})")
    return (f"the probe is refined for stage 2's first {free_iterations} iterations, then held "
            "to its end")


def rms_A(update_A: np.ndarray) -> float:
    """RMS length of a ``(N, 2)`` update, Å."""
    return float(np.sqrt(np.mean(np.sum(update_A**2, axis=1)))) if update_A.size else 0.0


def decide_upsample(
    patterns: np.ndarray, config: ReconstructionConfig
) -> tuple[UpsampleDecision, ReconstructionConfig, Geometry]:
    """``engine.upsample`` for these patterns (:mod:`icgd_core.engine.upsampling`), the config
    with that factor in place of ``auto`` (for the engine; the run keeps ``config``) and its
    geometry: the one derivation of the run's window and pixel, which the initial state and
    the engine's plan are both given."""
    detector = check_geometry(config, patterns.shape[-2:])
    decision = choose_upsample(
        patterns, config.engine.upsample, bright_field_radius_px=detector.aperture_radius_px,
        defocus_over_depth=_defocus_over_depth(config),
    )
    engine = config.engine.model_copy(update={"upsample": decision.factor})
    resolved = config.model_copy(update={"engine": engine})
    return decision, resolved, check_geometry(resolved, patterns.shape[-2:])


def transpose_patterns(patterns: np.ndarray, *, owned: bool) -> np.ndarray:
    """The patterns with their detector axes swapped: a view (the engine's plan copies them
    anyway), or (``owned``: the caller holds the only reference and hands it over)
    ``patterns`` itself, transposed in place a block at a time, so that no second
    pattern-sized array is made."""
    if not owned:
        return np.swapaxes(patterns, -1, -2)
    if patterns.ndim != 3 or patterns.shape[-1] != patterns.shape[-2]:
        raise ValueError(f"patterns: need a square (N, K, K) stack, got {patterns.shape}")
    for first in range(0, patterns.shape[0], _TRANSPOSE_PATTERNS):
        block = patterns[first : first + _TRANSPOSE_PATTERNS]
        block[...] = np.swapaxes(block, -1, -2).copy()
    return patterns


def initial_checkpoint(
    dataset: Dataset,
    config: ReconstructionConfig,
    callback: Callable[[ProgressReport], None] | None,
    patterns: np.ndarray,
    geometry: Geometry,
    message: str | None = None, *, config_json: str, owned: bool = False,
) -> tuple[Checkpoint, np.ndarray]:
    """Stage 0 and the initial engine state, as a checkpoint at iteration 0 (and the patterns
    as calibrated). ``config`` has ``engine.upsample`` resolved (:func:`decide_upsample`), and
    ``geometry`` is its :func:`~icgd_core.config.check_geometry`; ``config_json`` is the run's
    own config, as the checkpoint records it. ``message`` rides on the calibration's report.
    ``owned``: ``patterns`` are the caller's alone (a single-use dataset's), so a transposition
    found by the calibration is made in place."""
    started = time.perf_counter()
    nominal = np.asarray(dataset.positions_nominal_A, dtype=np.float64)
    calibrated = nominal
    calibration: dict[str, Any] | None = None
    transposed = False
    if config.calibration.enabled:
        try:
            result = calibrate(
                patterns,
                dataset.scan_shape,
                nominal,
                config.experiment.scan_step_A,
                config.experiment.pixel_invA * config.data.detector_bin,
                config.calibration,
                experiment=config.experiment,
                # Its own stream, so the engine's (seeded below) is the same with or without.
                rng=np.random.default_rng((config.seed, 1)),
            )
        except CalibrationUndetermined as exc:  # the data cannot say: keep the nominal raster
            calibration = {"applied": False, "reason": f"declined, nominal raster kept: {exc}"}
        else:
            calibration = result.as_dict()
            if result.applied:  # else the nominal raster and the patterns as they are
                calibrated = apply_to_positions(nominal, nominal.mean(axis=0), result)
                transposed = bool(result.transpose_detected)
                if transposed and owned:  # as apply_to_patterns does, without a second stack
                    patterns = transpose_patterns(patterns, owned=True)
                else:
                    patterns = apply_to_patterns(patterns, result)
        if callback is not None:
            callback(
                ProgressReport(
                    stage=Stage.CALIBRATION,
                    stage_iteration=1,
                    stage_iterations_total=1,
                    iteration=0,
                    iterations_total=total_iterations(config),
                    error=float("nan"),  # no model yet
                    position_update_rms_A=rms_A(calibrated - nominal),
                    message=message,
                )
            )
    state = initial_state(patterns, calibrated, geometry, config.experiment, config.data)
    rng = np.random.default_rng(config.seed)
    checkpoint = Checkpoint(
        config_json=config_json,
        next_iteration=0,
        state=state,
        positions_nominal_A=nominal,
        positions_calibrated_A=calibrated,
        patterns_transposed=transposed,
        rng_state=dict(rng.bit_generator.state),
        calibration=calibration,
        log=RunLog(
            shifts={name: np.zeros_like(nominal) for name in SHIFT_CLASSES},
            timings_s={"calibration": time.perf_counter() - started},
        ),
    )
    return checkpoint, patterns


def check_counts(mean_counts: float, config: ReconstructionConfig, model: NoiseModel) -> None:
    """Refuse to refine positions from counted patterns too dark to say where they are
    (``positions.min_counts_per_position``): the updates would fit the noise. ``mean_counts``:
    a pattern's mean total (:attr:`icgd_core.engine.EpiePlan.mean_intensity`, read before the
    intensities became amplitudes)."""
    floor = config.positions.min_counts_per_position
    if config.mode is Mode.NONE or floor == 0 or model is not NoiseModel.POISSON:
        return  # intensities of uncounted data have no absolute scale to compare
    mean = float(mean_counts)
    if mean < floor:
        raise ConfigError(
            f"mode: the patterns hold {mean:.0f} electrons on average, fewer than the "
            f"{floor:g} (positions.min_counts_per_position) at which refined positions get "
            "closer to the truth than the nominal raster; at this dose the position updates "
            "fit the noise. Reconstruct with mode = none (positions fixed), or set "
            "positions.min_counts_per_position = 0 to refine them anyway"
        )
