"""The workflow's stages as data: where each runs in the schedule, what happens on entering it
and which position update it applies, per mode (paper Fig. 7; see :mod:`icgd_core.workflow`),
and when a stage has converged (``schedule.stopping = converged``)."""

from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from icgd_core.config import Mode, ReconstructionConfig, ScheduleConfig, Stopping
from icgd_core.workflow_types import RunLog, Stage

__all__ = [
    "EntryAction",
    "PositionPolicy",
    "StageSpan",
    "span_at",
    "stage_plan",
    "stage_table",
    "total_iterations",
    "track_convergence",
]


class EntryAction(StrEnum):
    """What a stage does before its first iteration."""

    NONE = "none"
    TAKE_STAGE_B = "take_stage_b"
    """``icgd`` stage 3: save object, probe and positions at B, the stage-4 restart point."""
    RESTART_FROM_B = "restart_from_b"
    """``icgd`` stage 4 after a stage 3: HPF on the stage-3 shifts, restart from B moved by it."""


class PositionPolicy(StrEnum):
    """Which position update a stage applies after each ePIE iteration."""

    FIXED = "fixed"
    """Positions fixed."""
    CONSTRAINED = "constrained"
    """GD shifts split by the affine, line and LPF constraints, the object deformed."""
    PLAIN = "plain"
    """Plain GD, counted in the ``unconstrained`` shifts (mode ``gd``)."""
    PLAIN_FOR_HPF = "plain_for_hpf"
    """Plain GD whose moves the restart at C undoes but for their HPF part (``icgd`` stage 3),
    so no shift class counts them."""


@dataclass(frozen=True)
class StageSpan:
    """One stage of a run: global iterations ``[first, end)`` and its rules.
    ``follows_affine_probe``: ``icgd``'s stage 2, where ``affine.probe = hold`` may hold the
    probe (after ``affine.probe_free_iterations``, counted from ``first``) and its progress
    note is given; ``keep_defocus`` acts wherever positions move instead."""

    stage: Stage
    first: int
    end: int
    on_entry: EntryAction
    positions: PositionPolicy
    follows_affine_probe: bool = False


def stage_plan(config: ReconstructionConfig) -> tuple[tuple[Stage, int, int], ...]:
    """The iterative stages as ``(stage, first, end)`` global iteration ranges, empty ones out.

    In ``icgd`` mode with the HPF constraint disabled, stage 3 has nothing to feed and is
    skipped: stage 4 follows B directly.
    """
    s = config.schedule
    c = s.B if (config.mode is Mode.ICGD and not config.hpf.enabled) else s.C
    ranges = (
        (Stage.STAGE1, 0, s.A),
        (Stage.STAGE2, s.A, s.B),
        (Stage.STAGE3, s.B, c),
        (Stage.STAGE4, c, c + s.final),
    )
    return tuple(r for r in ranges if r[2] > r[1])


def total_iterations(config: ReconstructionConfig) -> int:
    """Iterations of the whole schedule."""
    plan = stage_plan(config)
    return plan[-1][2] if plan else 0


def _rules(
    mode: Mode, with_stage3: bool
) -> dict[Stage, tuple[EntryAction, PositionPolicy, bool]]:
    """Per stage of ``mode``: (entry action, position policy, follows ``affine.probe``).
    ``with_stage3``: the plan runs a stage 3 (else stage 4 has no snapshot to restart from)."""
    fixed = (EntryAction.NONE, PositionPolicy.FIXED, False)
    if mode is Mode.ICGD:
        restart = EntryAction.RESTART_FROM_B if with_stage3 else EntryAction.NONE
        return {
            Stage.STAGE1: fixed,
            Stage.STAGE2: (EntryAction.NONE, PositionPolicy.CONSTRAINED, True),
            Stage.STAGE3: (EntryAction.TAKE_STAGE_B, PositionPolicy.PLAIN_FOR_HPF, False),
            Stage.STAGE4: (restart, PositionPolicy.FIXED, False),
        }
    if mode is Mode.GD:
        plain = (EntryAction.NONE, PositionPolicy.PLAIN, False)
        return {Stage.STAGE1: fixed, Stage.STAGE2: plain, Stage.STAGE3: plain, Stage.STAGE4: fixed}
    if mode is Mode.NONE:
        return {stage: fixed for stage in (Stage.STAGE1, Stage.STAGE2, Stage.STAGE3, Stage.STAGE4)}
    raise ValueError(f"unknown mode {mode!r}")


def stage_table(
    config: ReconstructionConfig, ends: Mapping[str, int] | None = None
) -> tuple[StageSpan, ...]:
    """The stages :func:`stage_plan` runs, each with its rules in ``config.mode``.

    ``ends``: the realised end (global iteration) of the stages done so far, by stage name
    (:attr:`~icgd_core.workflow_types.RunLog.stage_ends`). Each stage starts where the one
    before it ended and runs at most its planned length, so with no ends, or the planned
    ones (``schedule.stopping = fixed``), this is the plan itself.
    """
    plan = stage_plan(config)
    rules = _rules(config.mode, any(stage is Stage.STAGE3 for stage, _, _ in plan))
    realised = ends or {}
    spans = []
    first = 0
    for stage, planned_first, planned_end in plan:
        end = realised.get(stage.value, first + planned_end - planned_first)
        if not first < end <= first + planned_end - planned_first:
            raise ValueError(
                f"{stage.value} cannot end at iteration {end}: it starts at {first} and runs "
                f"at most {planned_end - planned_first} iterations"
            )
        spans.append(StageSpan(stage, first, end, *rules[stage]))
        first = end
    return tuple(spans)


def _detrended(change_A: np.ndarray) -> np.ndarray:
    """An ``(N, 2)`` change (Å) without its mean: a common translation of the scan (with the
    object) changes no pattern, so it is no progress."""
    return change_A - change_A.mean(axis=0)


def _drift_rate_A(change_A: np.ndarray, previous_A: np.ndarray, window: int) -> float:
    """The steady drift in two successive blocks' net changes ``Δ₂``, ``Δ₁`` (``(N, 2)`` Å,
    ``window`` iterations each), as an RMS rate, Å/iteration. With ``Δₖ = d·window + xₖ −
    xₖ₋₁`` (a drift ``d`` plus positions that fluctuate about it independently from block to
    block, by noise or by an oscillating update), ``E|Δ₂|² = |d·window|² + 2σ²`` and
    ``E⟨Δ₂, Δ₁⟩ = |d·window|² − σ²``, so ``|d| = √((|Δ₂|² + 2⟨Δ₂, Δ₁⟩) / 3) / window``."""
    n = max(1, len(change_A))
    power = float(np.sum(change_A**2)) / n
    covariance = float(np.sum(change_A * previous_A)) / n
    return float(np.sqrt(max(0.0, (power + 2.0 * covariance) / 3.0))) / window


def track_convergence(
    span: StageSpan, log: RunLog, schedule: ScheduleConfig, tracked_A: np.ndarray
) -> tuple[RunLog, str | None]:
    """After an iteration of ``span``: the log with its convergence blocks advanced, and why
    the stage has converged (or none).

    Under ``schedule.stopping = fixed`` nothing is tracked. Under ``converged`` (see
    :class:`~icgd_core.config.Stopping`) the stage is cut into blocks of ``window`` iterations
    from its first; at the end of each block, once it has run ``min_stage_iterations``:
    positions fixed, it has converged when the error's mean relative decrease per iteration
    over the block is below ``error_decrease``; positions moving, when at this block's end and
    the one before the positions' drift (:func:`_drift_rate_A`, from the last blocks' net
    changes less their mean translation) times the iterations then left to the stage's bound
    was below ``shift_tol_A``: a slow drift is real progress and is assumed to keep its pace
    to the bound, while noise and oscillation have no direction and add nothing.
    ``tracked_A``: the positions after the iteration, ``(N, 2)`` Å. A stage at its planned end
    is not "converged": it ends there anyway.
    """
    stopping = schedule.stopping
    if stopping is Stopping.FIXED:
        return log, None
    if stopping is not Stopping.CONVERGED:
        raise ValueError(f"unknown schedule.stopping {stopping!r}")
    iteration, window = len(log.error), schedule.window
    if log.mark_iteration <= span.first:  # the stage's first iteration: its first block starts
        return log.marked(iteration, tracked_A.copy(), None, ()), None
    if iteration - log.mark_iteration < window or log.mark_A is None:
        return log, None
    change = _detrended(tracked_A - log.mark_A)
    rates = log.block_rates_A
    if log.step_A is not None:
        rates = (*rates, _drift_rate_A(change, log.step_A, window))
    log = log.marked(iteration, tracked_A.copy(), change, rates)
    done, left = iteration - span.first, span.end - iteration
    if left <= 0 or done < schedule.min_stage_iterations:
        return log, None
    policy = span.positions
    if policy is PositionPolicy.FIXED:
        before, now = log.error[-window - 1], log.error[-1]
        decrease = (before - now) / (window * now) if now > 0 else 0.0
        if decrease >= schedule.error_decrease:
            return log, None
        return log, (
            f"the error fell by {decrease:.2e} of itself per iteration over the last {window} "
            f"iterations, below schedule.error_decrease = {schedule.error_decrease:g}"
        )
    if policy not in (PositionPolicy.CONSTRAINED, PositionPolicy.PLAIN,
                      PositionPolicy.PLAIN_FOR_HPF):
        raise ValueError(f"unknown position policy {policy!r}")
    # the drift times the iterations then left, at this block's end and the one before
    remaining = [rate * (left + window * back) for back, rate in enumerate(reversed(rates[-2:]))]
    if len(remaining) < 2 or max(remaining) >= schedule.shift_tol_A:
        return log, None
    return log, (
        f"the positions drift by {rates[-1]:.2e} Å per iteration (after {rates[-2]:.2e}; "
        f"their net change over the last {window}-iteration blocks less what fluctuates), "
        f"{remaining[0]:.2e} Å over the {left} iterations left, below schedule.shift_tol_A = "
        f"{schedule.shift_tol_A:g} Å"
    )


def span_at(table: tuple[StageSpan, ...], iteration: int) -> StageSpan:
    """The stage that runs global iteration ``iteration``."""
    for span in table:
        if span.first <= iteration < span.end:
            return span
    raise ValueError(f"iteration {iteration} is outside the schedule")
