"""The iCGD workflow (paper Fig. 7): calibration, then four stages of ePIE with position updates.

First ``engine.upsample = auto`` is resolved on the patterns (:mod:`icgd_core.engine.upsampling`;
the decision goes to the results and the first progress report). Stage 0: geometric calibration
(optional). Stage 1, iterations ``[0, A)``: ePIE, positions fixed.
Stage 2, ``[A, B)``: ePIE + GD shifts, constrained by the affine, line and LPF constraints, the
object deformed by the affine + LPF part; the unclaimed rest moves positions as plain GD
(``positions.stage2_remainder = apply``), toward its empirical-Bayes estimate on counted data
(``posterior``), or not at all (``discard``). Stage 3,
``[B, C)``: ePIE + plain GD; at C the HPF constraint acts on ``D = positions_C − positions_B``.
Stage 4: restore the state saved at B, move positions by the HPF shifts (plus D's frequencies
below k_l when ``hpf.low_frequencies`` is ``stage3``; on counted data with
``positions.noise_prior``, the part no constraint claims shrunk to its empirical-Bayes
estimate), refine object and probe for ``final`` iterations. Modes ``gd`` (stages 2–3 plain
GD, no restore) and ``none`` (positions fixed) run the same schedule for comparison.

The stages are data (:mod:`icgd_core.workflow_stages`: what each does on entry, which position
update it applies). Under ``schedule.stopping = converged`` a stage ends once its measured
criterion holds (:func:`~icgd_core.workflow_stages.track_convergence`), its count an upper bound,
and the next starts there; the boundaries reached are in the run log, so checkpoints and results
carry them. The workflow reports through one callback and never prints; all state lives
in a :class:`~icgd_core.checkpoint.Checkpoint` (engine state, run log, stage-B snapshot), so a
run can stop and resume anywhere.
"""

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from icgd_core.checkpoint import Checkpoint, StageBSnapshot
from icgd_core.config import (
    LowFrequencySource,
    Mode,
    NoiseModel,
    ReconstructionConfig,
    Stage2Remainder,
)
from icgd_core.constraints import (
    AffineComponent,
    affine_component,
    affine_field,
    bragg_cutoff_invA,
    cramer_rao_A2,
    deform_object,
    hpf_component,
    jitter_map_step,
    jitter_prior,
    jitter_weights,
    line_component,
    lpf_component,
)
from icgd_core.engine import (
    EngineState,
    EpiePlan,
    UpsampleDecision,
    ensure_margin,
    epie_iteration,
    keep_quadratic_phase,
)
from icgd_core.io import Dataset
from icgd_core.workflow_stages import (
    EntryAction,
    PositionPolicy,
    StageSpan,
    span_at,
    stage_plan,
    stage_table,
    track_convergence,
)
from icgd_core.workflow_start import (
    check_counts,
    decide_upsample,
    initial_checkpoint,
    position_step,
    rms_A,
    stage2_probe,
    transpose_patterns,
)
from icgd_core.workflow_types import (
    ProgressReport,
    ReconstructionResult,
    ReconstructionStopped,
    RunLog,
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


class _Run:
    """Mutable state of one run between checkpoints (private to :func:`reconstruct`)."""

    def __init__(self, checkpoint: Checkpoint, config: ReconstructionConfig, plan: EpiePlan,
                 scan_shape: tuple[int, int], upsample: UpsampleDecision):
        self.config = config
        self.upsample = upsample
        self.plan = plan
        self.scan_shape = scan_shape
        self.checkpoint = checkpoint  # the start: what stage 0 fixed stays there
        self.state: EngineState = checkpoint.state
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = checkpoint.rng_state
        self.iteration = checkpoint.next_iteration
        self.log: RunLog = checkpoint.log
        self.stage_b: StageBSnapshot | None = checkpoint.stage_b
        self.k_cut: float | None = checkpoint.k_cut_invA
        self.stage2_probe = stage2_probe(config, plan.noise_model)
        self.position_step = position_step(config)
        self.table = stage_table(config, self.log.stage_ends)  # the boundaries reached so far

    @property
    def total(self) -> int:
        """Iterations of the run: under ``schedule.stopping = converged`` the most it may still
        take, given the boundaries reached so far."""
        return self.table[-1].end if self.table else 0

    def _stage_length(self, stage: Stage) -> int:
        """Iterations ``stage`` runs (or, not yet ended, may run); 0 if the plan skips it."""
        return next((s.end - s.first for s in self.table if s.stage is stage), 0)

    # -- the stages' position updates -------------------------------------------------------
    def _pieces(self, stage_iteration: int) -> int:
        """Line pieces per row at this stage-2 iteration."""
        line = self.config.line
        pieces = 1 + max(0, stage_iteration) // line.pieces_every
        return min(pieces, line.max_pieces or max(1, self.scan_shape[1] // 2))

    def _classes(
        self, field_A: np.ndarray, positions_A: np.ndarray, pieces: int, affine_weight: float
    ) -> tuple[AffineComponent | None, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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
        """Whether the jitter prior acts (``positions.noise_prior``, ``icgd``, counted data):
        the shrinkage at C, and the stage-2 step of ``stage2_remainder = posterior``."""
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
            update_probe=False, position_step=self.position_step,
        )
        last_pieces = self._pieces(self._stage_length(Stage.STAGE2) - 1)  # as stage 2 ended
        deviation = self._unclaimed_deviation(target_A, last_pieces)
        weight = self._posterior_weights(deviation, probe.gd_denominator)
        return -(1.0 - weight) * deviation

    def _unclaimed_deviation(self, positions_A: np.ndarray, pieces: int) -> np.ndarray:
        """The part of ``positions_A − calibrated raster`` that no constraint class claims."""
        reference = self.checkpoint.positions_calibrated_A
        return self._unclaimed(positions_A - reference, reference, pieces)

    def _posterior_weights(self, estimate_A: np.ndarray,
                           denominator: np.ndarray | None) -> np.ndarray:
        """The jitter prior's posterior-mean weights ``s² / (s² + κ v)`` (N, 2) for the
        per-position estimates ``estimate_A``, ``v`` from EQ5's Σ|g|² (``denominator``)."""
        if denominator is None:
            raise ValueError("the engine returned no GD denominator for a position step")
        bound = cramer_rao_A2(denominator, float(self.state.pixel_size_A))
        return jitter_weights(jitter_prior(estimate_A, bound), bound)

    def _map_remainder(self, residual_A: np.ndarray, denominator: np.ndarray | None,
                       pieces: int) -> np.ndarray:
        """Stage 2 under ``positions.stage2_remainder = posterior`` (counted data,
        ``positions.noise_prior``): the step of the unclaimed part ``R`` toward its posterior
        mean instead of the noisy per-position fit.

        The step is taken as reaching the per-position estimate, ``ê = R + r`` (``r``: this
        step's unclaimed part); the posterior mean is ``w ê``, ``w = s² / (s² + κ v)``
        (:mod:`icgd_core.constraints.noise`, ``s²`` and ``κ`` fitted to ``ê`` and the bound
        ``v`` of this pass), so the step is ``w r − (1 − w) R``: where a position's information
        is high (``w → 1``) it is plain GD, where low it pulls ``R`` back toward the raster.
        One EQ5 step in fact moves a position about a quarter of the way (0.22–0.31 measured
        with the true object), but ``ê = R + 4r`` carries four times the step's fluctuation
        from pass to pass, and the weights then follow it: after 300 stage-2 iterations on the
        test's 16×16 scan at 1e5 e/Å² that left 0.57 Å where this leaves 0.21 Å (nominal 0.25
        Å); the cost is a slower approach on short schedules. Without the step ``R`` follows
        the object's fit to the same noise and random-walks away.
        """
        current = self._unclaimed_deviation(self.state.positions_A, pieces)
        weight = self._posterior_weights(current + residual_A, denominator)
        return jitter_map_step(current, residual_A, weight)

    def _constrained_update(self, d: np.ndarray, stage_iteration: int,
                            denominator: np.ndarray | None) -> np.ndarray:
        """Stage 2 (``icgd``): split the raw GD shifts into the constrained classes."""
        cfg = self.config
        positions = self.state.positions_A
        pieces = self._pieces(stage_iteration)
        fit, affine, line, d_lpf, residual = self._classes(
            d, positions, pieces, cfg.affine.weight
        )
        d_aff = np.zeros_like(d) if fit is None else fit.shift_A
        d_line = cfg.line.weight * line if cfg.line.enabled else line
        # What a weight below 1 leaves of a fitted class, for the remainder to carry.
        left = max(0.0, 1.0 - cfg.affine.weight) * affine + max(0.0, 1.0 - cfg.line.weight) * line
        remainder_policy = cfg.positions.stage2_remainder
        if remainder_policy is Stage2Remainder.APPLY:
            # Every part of the GD step moves at least as far as plain GD would move it.
            d_rest = residual + left
        elif remainder_policy is Stage2Remainder.POSTERIOR:
            unclaimed = (self._map_remainder(residual, denominator, pieces)
                         if self._noise_aware() else residual)
            d_rest = unclaimed + left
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
        self.log = self.log.plus_shifts(
            {"affine": d_aff, "line": d_line, "lpf": d_lpf, "unconstrained": d_rest}
        )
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
        k_cut: float = self.k_cut
        return k_cut

    def _end_of_stage3(self) -> np.ndarray:
        """At C (``icgd``): HPF on the stage-3 shifts, then restart from the state saved at B."""
        saved = self.stage_b
        if saved is None:
            raise ValueError("stage 4 restarts from the stage-B snapshot, and there is none")
        accumulated = self.state.positions_A - saved.positions_A
        step_A, k_cut = self.config.experiment.scan_step_A, self._k_cut()
        d_hpf = hpf_component(
            accumulated, self.scan_shape, step_A, k_cut, self.config.hpf.threshold
        )
        self.log = self.log.with_shifts({"hpf": d_hpf})
        source = self.config.hpf.low_frequencies
        if source is LowFrequencySource.STAGE3:
            d_low = lpf_component(accumulated, self.scan_shape, step_A, k_cut)
            self.log = self.log.plus_shifts({"lpf": d_low})
            d_hpf = d_hpf + d_low
        elif source is not LowFrequencySource.STAGE2:
            raise ValueError(f"unknown hpf.low_frequencies {source!r}")
        target = saved.positions_A + d_hpf
        if self._noise_aware():
            shrinkage = self._jitter_shrinkage(target)
            self.log = self.log.plus_shifts({"unconstrained": shrinkage})
            target = target + shrinkage
        before = self.state.positions_A
        self.state = ensure_margin(
            dataclasses.replace(
                self.state,
                object=saved.object.copy(),
                probe=saved.probe.copy(),
                object_origin_A=saved.object_origin_A,
                positions_A=target,
            ),
            _MARGIN_PX,
        )
        return self.state.positions_A - before

    # -- one iteration ----------------------------------------------------------------------
    def _enter(self, span: StageSpan) -> np.ndarray:
        """The stage's entry action (on its first iteration only); the position change it
        made, ``(N, 2)`` Å."""
        action = span.on_entry if self.iteration == span.first else EntryAction.NONE
        if action is EntryAction.NONE:
            return np.zeros_like(self.state.positions_A)
        if action is EntryAction.TAKE_STAGE_B:
            self.stage_b = StageBSnapshot.of(self.state)
            return np.zeros_like(self.state.positions_A)
        if action is EntryAction.RESTART_FROM_B:
            return self._end_of_stage3()
        raise ValueError(f"unknown entry action {action!r}")

    def _position_update(self, span: StageSpan, d: np.ndarray | None,
                         denominator: np.ndarray | None) -> np.ndarray:
        """The position update of ``span``'s policy from this iteration's GD shifts ``d``."""
        policy = span.positions
        if policy is PositionPolicy.FIXED:
            return np.zeros_like(self.state.positions_A)
        if d is None:
            raise ValueError("the engine returned no GD shifts for a stage that moves positions")
        if policy is PositionPolicy.CONSTRAINED:
            update = self._constrained_update(d, self.iteration - span.first, denominator)
        elif policy is PositionPolicy.PLAIN_FOR_HPF:
            update = d  # undone at C but for its HPF (and low-frequency) part
        elif policy is PositionPolicy.PLAIN:
            update = d
            self.log = self.log.plus_shifts({"unconstrained": d})
        else:
            raise ValueError(f"unknown position policy {policy!r}")
        self.state = ensure_margin(
            dataclasses.replace(self.state, positions_A=self.state.positions_A + update),
            _MARGIN_PX,
        )
        return update

    def step(self, span: StageSpan) -> float:
        """One iteration of ``span``'s stage; the RMS of its position update, Å."""
        cfg = self.config
        restart_update = self._enter(span)
        moves = span.positions is not PositionPolicy.FIXED
        update_probe = (
            cfg.engine.beta > 0
            and self.iteration >= cfg.engine.probe_update_start
            and not self.stage2_probe.holds(span, self.iteration)
        )
        result = epie_iteration(
            self.plan,
            self.state,
            rng=self.rng,
            update_object=True,
            update_probe=update_probe,
            position_step=self.position_step if moves else None,
        )
        state = result.state
        if update_probe and self.stage2_probe.keeps_defocus(span):
            state = dataclasses.replace(state, probe=keep_quadratic_phase(
                self.state.probe, state.probe, float(state.pixel_size_A)))
        self.state = state
        update = self._position_update(span, result.shifts_A, result.gd_denominator)
        update = update + restart_update
        self.log = self.log.recorded(float(result.error), rms_A(update))
        self.iteration += 1
        return self.log.position_update_rms_A[-1]

    def close_stage(self, span: StageSpan) -> str | None:
        """After an iteration of ``span``: record the stage's end if it has reached its planned
        end or converged (``schedule.stopping``), with the boundaries that follow; the message
        for the progress report when it ended early, else none."""
        self.log, early = track_convergence(
            span, self.log, self.config.schedule, self.state.positions_A
        )
        if early is None and self.iteration != span.end:
            return None
        self.log = self.log.reached(
            span.stage.value, self.state.positions_A.copy(), end=self.iteration, early=early
        )
        self.table = stage_table(self.config, self.log.stage_ends)
        if early is None:
            return None
        return (
            f"{span.stage.title_in(self.config.mode)} ended after {self.iteration - span.first} "
            f"of at most {span.end - span.first} iterations (schedule.stopping = converged): "
            f"{early}"
        )

    # -- snapshots ----------------------------------------------------------------------------
    def snapshot(self) -> Checkpoint:
        """The run as a checkpoint before its next iteration (the engine's arrays copied)."""
        s = self.state
        return dataclasses.replace(
            self.checkpoint,
            next_iteration=self.iteration,
            state=dataclasses.replace(
                s, object=s.object.copy(), probe=s.probe.copy(), positions_A=s.positions_A.copy()
            ),
            rng_state=dict(self.rng.bit_generator.state),
            k_cut_invA=self.k_cut,
            log=self.log,
            stage_b=self.stage_b,
        )

    def result(self, completed: bool, stage: str) -> ReconstructionResult:
        """The run's result so far; ``stage``: the stage it is in or ended in."""
        c, s = self.checkpoint, self.state
        return ReconstructionResult(
            object=s.object.copy(),
            probe=s.probe.copy(),
            object_origin_A=np.asarray(s.object_origin_A, dtype=np.float64),
            pixel_size_A=float(s.pixel_size_A),
            positions_nominal_A=c.positions_nominal_A,
            positions_calibrated_A=c.positions_calibrated_A,
            positions_final_A=s.positions_A.copy(),
            log=self.log,
            calibration=c.calibration,
            k_cut_invA=self.k_cut,
            config_json=self.config.model_dump_json(),
            completed=completed,
            stage=stage,
            iteration=self.iteration,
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
    decision, resolved, geometry = decide_upsample(patterns, config)
    message = decision.message() if decision.chosen else None
    if resume_from is None:
        checkpoint, patterns = initial_checkpoint(
            dataset, resolved, callback, patterns, geometry, message,
            config_json=config.model_dump_json(), owned=owned,
        )
        if config.calibration.enabled:
            message = None  # the calibration's report carried it
    else:
        if resume_from.config_json != config.model_dump_json():
            raise ValueError("the checkpoint was written by a run with a different config")
        checkpoint = resume_from
        if checkpoint.patterns_transposed:
            patterns = transpose_patterns(patterns, owned=owned)
        window = geometry.window_px
        if np.shape(checkpoint.state.probe) != (window, window):
            raise ValueError(
                f"the checkpoint's {np.shape(checkpoint.state.probe)} probe does not match the "
                f"{window}-px window of engine.upsample = {decision.factor} on these patterns"
            )
    plan = EpiePlan(patterns, resolved.engine, geometry=geometry, overwrite=owned)
    del patterns  # owned: they are the plan's amplitudes now
    check_counts(plan.mean_intensity, config, plan.noise_model)
    if plan.probe_step_note is not None and resume_from is None:
        message = plan.probe_step_note if message is None else f"{message}; {plan.probe_step_note}"
    ny, nx = dataset.scan_shape
    run = _Run(checkpoint, config, plan, (int(ny), int(nx)), decision)
    stage_name = Stage.STAGE1.value
    try:
        while run.iteration < run.total:
            span = span_at(run.table, run.iteration)
            stage_name = span.stage.value
            started = time.perf_counter()
            update_rms = run.step(span)
            ended_early = run.close_stage(span)
            run.log = run.log.timed(stage_name, time.perf_counter() - started)
            entered = span.follows_affine_probe and run.iteration == span.first + 1
            for note in filter(None, (run.stage2_probe.note if entered else None, ended_early)):
                message = note if message is None else f"{message}; {note}"
            if callback is not None:
                now = span_at(run.table, run.iteration - 1)  # its end as recorded, if it ended
                callback(
                    ProgressReport(
                        stage=span.stage,
                        stage_iteration=run.iteration - span.first,
                        stage_iterations_total=now.end - now.first,
                        iteration=run.iteration - 1,
                        iterations_total=run.total,
                        error=run.log.error[-1],
                        position_update_rms_A=update_rms,
                        message=message,
                    )
                )
                message = None  # the decision is reported once, with the first report
            if on_checkpoint is not None and checkpoint_every and (
                run.iteration % checkpoint_every == 0 and run.iteration < run.total
            ):
                on_checkpoint(run.snapshot())
    except Exception as cause:
        raise ReconstructionStopped(run.result(False, stage_name), cause) from cause
    return run.result(True, stage_name)
