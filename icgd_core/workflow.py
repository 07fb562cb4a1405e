"""The iCGD workflow (paper Fig. 7): calibration, then four stages of ePIE with position updates.

First ``engine.upsample = auto`` is resolved on the patterns (:mod:`icgd_core.engine.upsampling`;
the decision goes to the results and the first progress report). Stage 0: geometric calibration
(optional). Stage 1, iterations ``[0, A)``: ePIE, positions fixed.
Stage 2, ``[A, B)``: ePIE + GD shifts, constrained by the affine, line and LPF constraints, the
object deformed by the affine + LPF part; the unclaimed rest moves positions as plain GD unless
``positions.stage2_remainder`` is ``discard``. Stage 3, ``[B, C)``: ePIE + plain GD; at C the HPF
constraint acts on ``D = positions_C − positions_B``. Stage 4: restore the state saved at B, move
positions by the HPF shifts (plus D's frequencies below k_l when ``hpf.low_frequencies`` is
``stage3``; on counted data with ``positions.noise_prior``, the part no constraint claims shrunk
to its empirical-Bayes estimate), refine object and probe for ``final`` iterations. Modes
``gd`` (stages 2–3 plain GD, no restore) and ``none`` (positions fixed) run the same schedule
for comparison.

The workflow reports through one callback and never prints; all state lives in a
:class:`~icgd_core.checkpoint.Checkpoint`, so a run can stop and resume anywhere.
"""

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from icgd_core.checkpoint import Checkpoint
from icgd_core.config import (
    LowFrequencySource,
    Mode,
    NoiseModel,
    ReconstructionConfig,
    Stage2Remainder,
)
from icgd_core.constraints import (
    affine_component,
    affine_field,
    bragg_cutoff_invA,
    cramer_rao_A2,
    deform_object,
    hpf_component,
    jitter_prior,
    jitter_weights,
    line_component,
    lpf_component,
)
from icgd_core.engine import (
    EpiePlan,
    UpsampleDecision,
    ensure_margin,
    epie_iteration,
)
from icgd_core.io import Dataset
from icgd_core.workflow_start import (
    check_counts,
    decide_upsample,
    initial_checkpoint,
    probe_hold_reason,
    rms_A,
    stage_plan,
    total_iterations,
    transpose_patterns,
)
from icgd_core.workflow_types import (
    ProgressReport,
    ReconstructionResult,
    ReconstructionStopped,
    Stage,
)

__all__ = [
    "Checkpoint",
    "ProgressReport",
    "ReconstructionResult",
    "ReconstructionStopped",
    "Stage",
    "reconstruct",
    "stage_plan",
]

_MARGIN_PX = 2  # object pixels kept free beyond every window, so moving positions stay inside


def _stage_at(plan, iteration: int) -> tuple[Stage, int, int]:
    for stage, first, end in plan:
        if first <= iteration < end:
            return stage, first, end
    raise ValueError(f"iteration {iteration} is outside the schedule")


class _Run:
    """Mutable state of one run between checkpoints (private to :func:`reconstruct`)."""

    def __init__(self, checkpoint: Checkpoint, config: ReconstructionConfig, plan: EpiePlan,
                 scan_shape: tuple[int, int], upsample: UpsampleDecision):
        self.config = config
        self.upsample = upsample
        self.plan = plan
        self.scan_shape = scan_shape
        self.checkpoint = checkpoint
        self.state = plan.state_from(checkpoint)
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = checkpoint.rng_state
        self.iteration = checkpoint.next_iteration
        self.error = list(checkpoint.error)
        self.update_rms = list(checkpoint.position_update_rms_A)
        self.shifts = {k: np.array(v) for k, v in checkpoint.shifts.items()}
        self.history = dict(checkpoint.positions_history)
        self.saved_b = checkpoint.saved_b
        self.k_cut = checkpoint.k_cut_invA
        self.timings = dict(checkpoint.timings_s)
        self.probe_hold = probe_hold_reason(config)

    # -- the stages' position updates -------------------------------------------------------
    def _pieces(self, stage_iteration: int) -> int:
        """Line pieces per row at this stage-2 iteration."""
        line = self.config.line
        pieces = 1 + max(0, stage_iteration) // line.pieces_every
        return min(pieces, line.max_pieces or max(1, self.scan_shape[1] // 2))

    def _classes(
        self, field_A: np.ndarray, positions_A: np.ndarray, pieces: int, affine_weight: float
    ) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The enabled constraint classes of a shift field ``(N, 2)``, each fitted to what the
        classes before it left: the affine fit (at ``affine_weight``; none when disabled) and
        the unweighted affine, line and LPF components, then what none of them explains."""
        cfg = self.config
        residual = field_A
        fit = None
        affine = np.zeros_like(field_A)
        line = np.zeros_like(field_A)
        lpf = np.zeros_like(field_A)
        if cfg.affine.enabled:
            centre = positions_A.mean(axis=0)
            fit = affine_component(residual, positions_A, centre, affine_weight)
            affine = affine_field(positions_A, centre, fit.matrix)
            residual = residual - affine
        if cfg.line.enabled:
            line = line_component(residual, self.scan_shape, pieces, 1.0)
            residual = residual - line
        if cfg.lpf.enabled:
            lpf = lpf_component(
                residual, self.scan_shape, cfg.experiment.scan_step_A, self._k_cut()
            )
            residual = residual - lpf
        return fit, affine, line, lpf, residual

    def _unclaimed(self, field_A: np.ndarray, positions_A: np.ndarray, pieces: int) -> np.ndarray:
        """What of a shift field ``(N, 2)`` no enabled constraint class (unweighted) explains."""
        return self._classes(field_A, positions_A, pieces, 1.0)[-1]

    def _noise_aware(self) -> bool:
        """Whether the jitter is shrunk at C (``positions.noise_prior``, ``icgd``, counted data)."""
        cfg = self.config
        return (cfg.positions.noise_prior and cfg.mode is Mode.ICGD
                and self.plan.noise_model is NoiseModel.POISSON)

    def _jitter_shrinkage(self, target_A: np.ndarray) -> np.ndarray:
        """At C (``positions.noise_prior``): the change that moves the unclaimed part ``e`` of
        the restart positions ``target_A`` to its empirical-Bayes estimate ``w e``,
        ``w = s² / (s² + κ v)`` (:mod:`icgd_core.constraints.noise`); ``v`` from EQ5's Σ|g|²
        at the positions and object of C."""
        probe = epie_iteration(
            self.plan, self.state, rng=np.random.default_rng((self.config.seed, 2)),
            update_object=False,
            update_probe=False, position_step=self.config.positions,
        )
        s = self.config.schedule
        reference = self.checkpoint.positions_calibrated_A
        deviation = self._unclaimed(target_A - reference, reference, self._pieces(s.B - s.A - 1))
        bound = cramer_rao_A2(probe.gd_denominator, float(self.state.pixel_size_A))
        weight = jitter_weights(jitter_prior(deviation, bound), bound)
        return -(1.0 - weight) * deviation

    def _constrained_update(self, d: np.ndarray, stage_iteration: int) -> np.ndarray:
        """Stage 2 (``icgd``): split the raw GD shifts into the constrained classes."""
        cfg = self.config
        positions = self.state.positions_A
        fit, affine, line, d_lpf, residual = self._classes(
            d, positions, self._pieces(stage_iteration), cfg.affine.weight
        )
        d_aff = np.zeros_like(d) if fit is None else fit.shift_A
        d_line = cfg.line.weight * line if cfg.line.enabled else line
        # What a weight below 1 leaves of a fitted class, for the remainder to carry.
        left = max(0.0, 1.0 - cfg.affine.weight) * affine + max(0.0, 1.0 - cfg.line.weight) * line
        remainder_policy = cfg.positions.stage2_remainder
        if remainder_policy is Stage2Remainder.APPLY:
            # Every part of the GD step moves at least as far as plain GD would move it.
            d_rest = residual + left
        elif remainder_policy is Stage2Remainder.DISCARD:
            d_rest = np.zeros_like(d)
        else:
            raise ValueError(f"unknown positions.stage2_remainder {remainder_policy!r}")
        deformation = d_aff + d_lpf
        if np.any(deformation):
            deformed = deform_object(
                self.state.object, self.state.pixel_size_A, self.state.object_origin_A,
                positions, deformation, self.scan_shape,
            )
            self.state = dataclasses.replace(self.state, object=deformed)
        self.shifts["affine"] += d_aff
        self.shifts["line"] += d_line
        self.shifts["lpf"] += d_lpf
        self.shifts["unconstrained"] += d_rest
        return d_aff + d_line + d_lpf + d_rest

    def _k_cut(self) -> float:
        """k_l in 1/Å: from the config, or once from the object at the start of stage 2."""
        if self.k_cut is None:
            if self.config.lpf.k_cut_invA is not None:
                self.k_cut = float(self.config.lpf.k_cut_invA)
            else:
                self.k_cut = float(
                    bragg_cutoff_invA(
                        self.state.object, self.state.pixel_size_A, self.config.lpf.fraction
                    ).k_cut_invA
                )
        return self.k_cut

    def _end_of_stage3(self) -> np.ndarray:
        """At C (``icgd``): HPF on the stage-3 shifts, then restart from the state saved at B."""
        saved = self.saved_b
        accumulated = self.state.positions_A - saved["positions_A"]
        step_A, k_cut = self.config.experiment.scan_step_A, self._k_cut()
        d_hpf = hpf_component(
            accumulated, self.scan_shape, step_A, k_cut, self.config.hpf.threshold
        )
        self.shifts["hpf"] = d_hpf
        source = self.config.hpf.low_frequencies
        if source is LowFrequencySource.STAGE3:
            d_low = lpf_component(accumulated, self.scan_shape, step_A, k_cut)
            self.shifts["lpf"] += d_low
            d_hpf = d_hpf + d_low
        elif source is not LowFrequencySource.STAGE2:
            raise ValueError(f"unknown hpf.low_frequencies {source!r}")
        target = saved["positions_A"] + d_hpf
        if self._noise_aware():
            shrinkage = self._jitter_shrinkage(target)
            self.shifts["unconstrained"] += shrinkage
            target = target + shrinkage
        before = self.state.positions_A
        self.state = ensure_margin(
            dataclasses.replace(
                self.state,
                object=saved["object"].copy(),
                probe=saved["probe"].copy(),
                object_origin_A=saved["object_origin_A"],
                positions_A=target,
            ),
            _MARGIN_PX,
        )
        return self.state.positions_A - before

    # -- one iteration ----------------------------------------------------------------------
    def step(self, stage: Stage, first: int) -> float:
        cfg = self.config
        mode = cfg.mode
        stage_iteration = self.iteration - first
        if stage is Stage.STAGE3 and stage_iteration == 0 and mode is Mode.ICGD:
            self.saved_b = {
                "object": self.state.object.copy(),
                "probe": self.state.probe.copy(),
                "positions_A": self.state.positions_A.copy(),
                "object_origin_A": np.array(self.state.object_origin_A),
            }
        restart_update = np.zeros_like(self.state.positions_A)
        if stage is Stage.STAGE4 and stage_iteration == 0 and self.saved_b is not None:
            restart_update = self._end_of_stage3()
        moves = stage in (Stage.STAGE2, Stage.STAGE3) and mode is not Mode.NONE
        update_probe = (
            cfg.engine.beta > 0
            and self.iteration >= cfg.engine.probe_update_start
            and not (stage is Stage.STAGE2 and self.probe_hold is not None)
        )
        result = epie_iteration(
            self.plan,
            self.state,
            rng=self.rng,
            update_object=True,
            update_probe=update_probe,
            position_step=cfg.positions if moves else None,
        )
        self.state = result.state
        update = np.zeros_like(self.state.positions_A)
        if moves:
            d = result.shifts_A
            if stage is Stage.STAGE2 and mode is Mode.ICGD:
                update = self._constrained_update(d, stage_iteration)
            elif mode is Mode.ICGD:
                update = d  # stage 3: undone at C but for its HPF (and low-frequency) part
            elif mode is Mode.GD:
                update = d
                self.shifts["unconstrained"] += d
            else:
                raise ValueError(f"unknown mode {mode!r}")
            self.state = ensure_margin(
                dataclasses.replace(self.state, positions_A=self.state.positions_A + update),
                _MARGIN_PX,
            )
        update = update + restart_update
        self.error.append(float(result.error))
        self.update_rms.append(rms_A(update))
        self.iteration += 1
        return self.update_rms[-1]

    # -- snapshots ----------------------------------------------------------------------------
    def snapshot(self) -> Checkpoint:
        return dataclasses.replace(
            self.checkpoint,
            next_iteration=self.iteration,
            object=self.state.object.copy(),
            probe=self.state.probe.copy(),
            positions_A=self.state.positions_A.copy(),
            object_origin_A=np.asarray(self.state.object_origin_A, dtype=np.float64),
            rng_state=self.rng.bit_generator.state,
            error=tuple(self.error),
            position_update_rms_A=tuple(self.update_rms),
            k_cut_invA=self.k_cut,
            saved_b=self.saved_b,
            shifts={k: v.copy() for k, v in self.shifts.items()},
            positions_history=dict(self.history),
            timings_s=dict(self.timings),
        )

    def result(self, completed: bool, stage: str) -> ReconstructionResult:
        c = self.checkpoint
        return ReconstructionResult(
            object=self.state.object.copy(),
            probe=self.state.probe.copy(),
            object_origin_A=np.asarray(self.state.object_origin_A, dtype=np.float64),
            pixel_size_A=float(self.state.pixel_size_A),
            positions_nominal_A=c.positions_nominal_A,
            positions_calibrated_A=c.positions_calibrated_A,
            positions_final_A=self.state.positions_A.copy(),
            positions_history=dict(self.history),
            shifts={k: v.copy() for k, v in self.shifts.items()},
            error=tuple(self.error),
            position_update_rms_A=tuple(self.update_rms),
            calibration=c.calibration,
            k_cut_invA=self.k_cut,
            config_json=self.config.model_dump_json(),
            completed=completed,
            stage=stage,
            iteration=self.iteration,
            timings_s=dict(self.timings),
            upsample=self.upsample.as_dict(),
        )


def reconstruct(
    dataset: Dataset,
    config: ReconstructionConfig,
    *,
    callback: Callable[[ProgressReport], None] | None = None,
    resume_from: Checkpoint | None = None,
    checkpoint_every: int = 0,
    on_checkpoint: Callable[[Checkpoint], None] | None = None,
) -> ReconstructionResult:
    """Run the workflow of ``config.mode`` on ``dataset``; see the module docstring.

    ``callback`` receives one :class:`ProgressReport` per iteration (and one for calibration)
    and may raise to stop: the run then raises :class:`ReconstructionStopped` carrying the
    partial result. Every ``checkpoint_every`` iterations ``on_checkpoint`` receives a
    :class:`Checkpoint`; ``resume_from`` continues from one, ending identical to an
    uninterrupted run.

    Memory: a :attr:`~icgd_core.io.Dataset.single_use` dataset hands its patterns over; the
    run reads the intensities it needs (upsample decision, calibration, initial probe, dose
    premise) and then turns them into the engine's amplitudes in place, so it holds one
    pattern-sized array, and the dataset is spent. Any other dataset is left as it is and the
    run holds a copy (the amplitudes) beside it. Both give the same results, bit for bit.
    """
    # A single-use dataset hands its patterns over: they become the amplitudes in place, once
    # everything that reads the intensities (the upsample decision, calibration, the initial
    # probe, the dose premise) has read them. Otherwise the dataset's patterns are left alone.
    owned = dataset.single_use
    patterns = dataset.take_patterns() if owned else dataset.patterns
    # On resume the same patterns give the same decision (no state behind it).
    decision, resolved = decide_upsample(patterns, config)
    message = decision.message() if decision.chosen else None
    if resume_from is None:
        checkpoint, patterns = initial_checkpoint(
            dataset, resolved, callback, patterns, message, config_json=config.model_dump_json(),
            owned=owned,
        )
        if config.calibration.enabled:
            message = None  # the calibration's report carried it
    else:
        if resume_from.config_json != config.model_dump_json():
            raise ValueError("the checkpoint was written by a run with a different config")
        checkpoint = resume_from
        if checkpoint.patterns_transposed:
            patterns = transpose_patterns(patterns, owned=owned)
        window = patterns.shape[-1] * decision.factor
        if np.shape(checkpoint.probe) != (window, window):
            raise ValueError(
                f"the checkpoint's {np.shape(checkpoint.probe)} probe does not match the "
                f"{window}-px window of engine.upsample = {decision.factor} on these patterns"
            )
    plan = EpiePlan(patterns, resolved.engine, overwrite=owned)
    del patterns  # owned: they are the plan's amplitudes now
    check_counts(plan.mean_intensity, config, plan.noise_model)
    run = _Run(checkpoint, config, plan, tuple(dataset.scan_shape), decision)
    stages = stage_plan(config)
    total = total_iterations(config)
    stage_name = Stage.STAGE1.value
    try:
        while run.iteration < total:
            stage, first, end = _stage_at(stages, run.iteration)
            stage_name = stage.value
            started = time.perf_counter()
            update_rms = run.step(stage, first)
            run.timings[stage.value] = run.timings.get(stage.value, 0.0) + (
                time.perf_counter() - started
            )
            if run.iteration == end:
                run.history[stage.value] = run.state.positions_A.copy()
            if stage is Stage.STAGE2 and run.iteration == first + 1 and run.probe_hold:
                message = run.probe_hold if message is None else f"{message}; {run.probe_hold}"
            if callback is not None:
                callback(
                    ProgressReport(
                        stage=stage,
                        stage_iteration=run.iteration - first,
                        stage_iterations_total=end - first,
                        iteration=run.iteration - 1,
                        iterations_total=total,
                        error=run.error[-1],
                        position_update_rms_A=update_rms,
                        message=message,
                    )
                )
                message = None  # the decision is reported once, with the first report
            if on_checkpoint is not None and checkpoint_every and (
                run.iteration % checkpoint_every == 0 and run.iteration < total
            ):
                on_checkpoint(run.snapshot())
    except Exception as cause:
        raise ReconstructionStopped(run.result(False, stage_name), cause) from cause
    return run.result(True, stage_name)
