"""A checkpoint (engine state, run log, stage-B snapshot) reads back exactly as it was saved."""

import json

import numpy as np
import pytest

from icgd_core.checkpoint import Checkpoint
from icgd_core.config import ReconstructionConfig
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct


def _config(sim) -> ReconstructionConfig:
    data = json.loads(sim.to_config().model_dump_json())
    data["schedule"] = {"A": 2, "B": 4, "C": 6, "final": 1}
    data["engine"]["workers"] = 1
    return ReconstructionConfig.model_validate(data)


@pytest.fixture(scope="module")
def checkpoints(sim_compress_16):
    captured: list[Checkpoint] = []
    reconstruct(dataset_from_simulation(sim_compress_16), _config(sim_compress_16),
                checkpoint_every=1, on_checkpoint=captured.append)
    return {c.next_iteration: c for c in captured}


def _assert_same(a: Checkpoint, b: Checkpoint) -> None:
    for name in ("config_json", "next_iteration", "patterns_transposed", "rng_state",
                 "calibration", "k_cut_invA"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("object", "probe", "positions_A", "object_origin_A"):
        np.testing.assert_array_equal(getattr(a.state, name), getattr(b.state, name))
    assert a.state.pixel_size_A == b.state.pixel_size_A
    np.testing.assert_array_equal(a.positions_nominal_A, b.positions_nominal_A)
    np.testing.assert_array_equal(a.positions_calibrated_A, b.positions_calibrated_A)
    assert a.log.error == b.log.error
    assert a.log.position_update_rms_A == b.log.position_update_rms_A
    assert a.log.timings_s == b.log.timings_s
    for group in ("shifts", "positions_history"):
        mine, theirs = getattr(a.log, group), getattr(b.log, group)
        assert mine.keys() == theirs.keys(), group
        for key in mine:
            np.testing.assert_array_equal(mine[key], theirs[key])
    assert (a.stage_b is None) == (b.stage_b is None)
    if a.stage_b is not None and b.stage_b is not None:
        for name in ("object", "probe", "positions_A", "object_origin_A"):
            np.testing.assert_array_equal(getattr(a.stage_b, name), getattr(b.stage_b, name))


@pytest.mark.parametrize(("at", "stages_done"), [(3, {"stage1"}), (5, {"stage1", "stage2"})])
def test_save_then_load_gives_the_same_checkpoint(checkpoints, at, stages_done, tmp_path):
    """Inside stage 2 (no stage-B snapshot yet) and inside stage 3 (with it)."""
    checkpoint = checkpoints[at]
    assert set(checkpoint.log.positions_history) == stages_done
    assert (checkpoint.stage_b is not None) is ("stage2" in stages_done)
    loaded = Checkpoint.load(checkpoint.save(tmp_path / "checkpoint"))
    _assert_same(checkpoint, loaded)
