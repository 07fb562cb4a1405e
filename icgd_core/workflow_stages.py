"""The workflow's stages as data: where each runs in the schedule, what happens on entering it
and which position update it applies, per mode (paper Fig. 7; see :mod:`icgd_core.workflow`)."""

from dataclasses import dataclass
from enum import StrEnum

from icgd_core.config import Mode, ReconstructionConfig
from icgd_core.workflow_types import Stage

__all__ = [
    "EntryAction",
    "PositionPolicy",
    "StageSpan",
    "span_at",
    "stage_plan",
    "stage_table",
    "total_iterations",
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
    """One stage of a run: global iterations ``[first, end)`` and its rules. ``holds_probe``:
    the probe is held here when ``affine.probe`` asks for it."""

    stage: Stage
    first: int
    end: int
    on_entry: EntryAction
    positions: PositionPolicy
    holds_probe: bool = False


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
    """Per stage of ``mode``: (entry action, position policy, holds the probe).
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


def stage_table(config: ReconstructionConfig) -> tuple[StageSpan, ...]:
    """The stages :func:`stage_plan` runs, each with its rules in ``config.mode``."""
    plan = stage_plan(config)
    rules = _rules(config.mode, any(stage is Stage.STAGE3 for stage, _, _ in plan))
    return tuple(
        StageSpan(stage, first, end, *rules[stage]) for stage, first, end in plan
    )


def span_at(table: tuple[StageSpan, ...], iteration: int) -> StageSpan:
    """The stage that runs global iteration ``iteration``."""
    for span in table:
        if span.first <= iteration < span.end:
            return span
    raise ValueError(f"iteration {iteration} is outside the schedule")
