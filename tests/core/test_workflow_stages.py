"""The stage table: what each stage of each mode does on entry and which position update it
applies (the workflow dispatches on these, not on iteration numbers)."""

import pytest

from icgd_core.config import ReconstructionConfig
from icgd_core.simulate import SimulationParams
from icgd_core.workflow_stages import (
    EntryAction,
    PositionPolicy,
    span_at,
    stage_plan,
    stage_table,
    total_iterations,
)
from icgd_core.workflow_types import Stage

_SCHEDULE = {"A": 2, "B": 6, "C": 9, "final": 2}


def _config(mode: str, hpf: bool = True) -> ReconstructionConfig:
    return ReconstructionConfig.model_validate({
        "experiment": SimulationParams().experiment().model_dump(),
        "schedule": _SCHEDULE,
        "mode": mode,
        "hpf": {"enabled": hpf},
    })


def _rules(config: ReconstructionConfig) -> list[tuple[Stage, EntryAction, PositionPolicy, bool]]:
    return [(s.stage, s.on_entry, s.positions, s.follows_affine_probe) for s in stage_table(config)]


def test_icgd_takes_b_on_entering_stage3_and_restarts_from_it_in_stage4():
    assert _rules(_config("icgd")) == [
        (Stage.STAGE1, EntryAction.NONE, PositionPolicy.FIXED, False),
        (Stage.STAGE2, EntryAction.NONE, PositionPolicy.CONSTRAINED, True),
        (Stage.STAGE3, EntryAction.TAKE_STAGE_B, PositionPolicy.PLAIN_FOR_HPF, False),
        (Stage.STAGE4, EntryAction.RESTART_FROM_B, PositionPolicy.FIXED, False),
    ]


def test_icgd_without_hpf_skips_stage3_and_has_nothing_to_restart_from():
    assert _rules(_config("icgd", hpf=False)) == [
        (Stage.STAGE1, EntryAction.NONE, PositionPolicy.FIXED, False),
        (Stage.STAGE2, EntryAction.NONE, PositionPolicy.CONSTRAINED, True),
        (Stage.STAGE4, EntryAction.NONE, PositionPolicy.FIXED, False),
    ]


@pytest.mark.parametrize(("mode", "moving"), [("gd", PositionPolicy.PLAIN),
                                              ("none", PositionPolicy.FIXED)])
def test_comparison_modes_have_no_entry_actions(mode, moving):
    fixed = PositionPolicy.FIXED
    assert _rules(_config(mode)) == [
        (Stage.STAGE1, EntryAction.NONE, fixed, False),
        (Stage.STAGE2, EntryAction.NONE, moving, False),
        (Stage.STAGE3, EntryAction.NONE, moving, False),
        (Stage.STAGE4, EntryAction.NONE, fixed, False),
    ]


def test_table_spans_follow_the_plan_and_cover_every_iteration():
    config = _config("icgd")
    table = stage_table(config)
    assert [(s.stage, s.first, s.end) for s in table] == list(stage_plan(config))
    total = total_iterations(config)
    assert total == 11
    assert [span_at(table, i).stage for i in range(total)] == (
        [Stage.STAGE1] * 2 + [Stage.STAGE2] * 4 + [Stage.STAGE3] * 3 + [Stage.STAGE4] * 2
    )
    with pytest.raises(ValueError, match="outside the schedule"):
        span_at(table, total)
