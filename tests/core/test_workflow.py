"""The four-stage workflow's mechanics: stage order, progress, stop, checkpoint and resume."""

import json

import numpy as np
import pytest
import zarr

from icgd_core.checkpoint import Checkpoint
from icgd_core.config import ReconstructionConfig
from icgd_core.results import RESULT_KEYS, write_results
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import ReconstructionStopped, Stage, reconstruct, stage_plan

SCHEDULE = {"A": 3, "B": 8, "C": 11, "final": 3}


def _config(sim, **sections) -> ReconstructionConfig:
    data = json.loads(sim.to_config().model_dump_json())
    data["schedule"] = SCHEDULE
    data["engine"]["workers"] = 1
    data["line"]["pieces_every"] = 2
    for key, value in sections.items():
        data[key] = {**data[key], **value} if isinstance(value, dict) else value
    return ReconstructionConfig.model_validate(data)


@pytest.fixture(scope="module")
def small(sim_compress_16):
    return sim_compress_16, dataset_from_simulation(sim_compress_16)


def test_stage_plan_follows_the_schedule(small):
    sim, _ = small
    icgd = _config(sim)
    assert stage_plan(icgd) == (
        (Stage.STAGE1, 0, 3), (Stage.STAGE2, 3, 8), (Stage.STAGE3, 8, 11), (Stage.STAGE4, 11, 14)
    )
    no_hpf = _config(sim, hpf={"enabled": False})
    assert [s for s, *_ in stage_plan(no_hpf)] == [Stage.STAGE1, Stage.STAGE2, Stage.STAGE4]
    assert stage_plan(no_hpf)[-1] == (Stage.STAGE4, 8, 11)


def test_progress_reports_every_iteration_in_stage_order(small):
    sim, dataset = small
    reports = []
    config = _config(sim, hpf={"low_frequencies": "stage2"})
    result = reconstruct(dataset, config, callback=reports.append)
    assert reports[0].stage is Stage.CALIBRATION
    iterative = reports[1:]
    assert [r.iteration for r in iterative] == list(range(14))
    assert [r.stage for r in iterative] == (
        [Stage.STAGE1] * 3 + [Stage.STAGE2] * 5 + [Stage.STAGE3] * 3 + [Stage.STAGE4] * 3
    )
    assert all(1 <= r.stage_iteration <= r.stage_iterations_total for r in iterative)
    assert [r.stage_iteration for r in iterative[:3]] == [1, 2, 3]
    assert all(np.isfinite(r.error) and r.error > 0 for r in iterative)
    # positions are fixed in stage 1 and after the restart in stage 4, and move in stages 2–3
    assert all(r.position_update_rms_A == 0 for r in iterative[:3])
    assert all(r.position_update_rms_A > 0 for r in iterative[3:11])
    assert iterative[11].position_update_rms_A > 0  # the restart at C from B + HPF shifts
    assert all(r.position_update_rms_A == 0 for r in iterative[12:])
    assert result.completed
    assert set(result.positions_history) == {"stage1", "stage2", "stage3", "stage4"}
    assert len(result.error) == 14


def test_mode_none_never_moves_positions(small):
    sim, dataset = small
    result = reconstruct(dataset, _config(sim, mode="none", calibration={"enabled": False}))
    np.testing.assert_array_equal(result.positions_final_A, dataset.positions_nominal_A)
    assert not any(np.any(s) for s in result.shifts.values())


@pytest.mark.parametrize("low_frequencies", ["stage2", "stage3"])
def test_icgd_restarts_from_b_with_hpf_shifts(small, low_frequencies):
    """Stage 4 starts from B moved by the HPF shifts (plus stage 3's low frequencies if
    asked), and the per-class shifts add up to the total correction."""
    sim, dataset = small
    config = _config(sim, calibration={"enabled": False}, hpf={"low_frequencies": low_frequencies})
    result = reconstruct(dataset, config)
    restart = result.positions_final_A - result.positions_history["stage2"]
    if low_frequencies == "stage2":
        np.testing.assert_allclose(restart, result.shifts["hpf"], atol=1e-12)
    else:
        assert np.abs(restart - result.shifts["hpf"]).max() > 1e-6
    total = sum(result.shifts[k] for k in ("affine", "line", "lpf", "hpf", "unconstrained"))
    np.testing.assert_allclose(
        result.positions_final_A, result.positions_calibrated_A + total, atol=1e-9
    )


def test_gd_mode_shifts_add_up(small):
    sim, dataset = small
    result = reconstruct(dataset, _config(sim, mode="gd"))
    assert not any(np.any(result.shifts[k]) for k in ("affine", "line", "lpf", "hpf"))
    np.testing.assert_allclose(
        result.positions_final_A,
        result.positions_calibrated_A + result.shifts["unconstrained"],
        atol=1e-9,
    )


@pytest.mark.parametrize("stop_at", [1, 5, 9, 12])
def test_resume_from_checkpoint_equals_uninterrupted(small, stop_at, tmp_path):
    """Stop inside each stage, resume from the last checkpoint written to disk: same end."""
    sim, dataset = small
    config = _config(sim)
    reference = reconstruct(dataset, config)
    path = tmp_path / "checkpoint"

    def stop(report):
        if report.stage is not Stage.CALIBRATION and report.iteration == stop_at:
            raise KeyError("stop")

    with pytest.raises(ReconstructionStopped) as info:
        reconstruct(dataset, config, callback=stop, checkpoint_every=1,
                    on_checkpoint=lambda c: c.save(path))
    assert isinstance(info.value.cause, KeyError)
    assert not info.value.partial.completed
    checkpoint = Checkpoint.load(path)
    assert checkpoint.next_iteration == stop_at
    resumed = reconstruct(dataset, config, resume_from=checkpoint)
    np.testing.assert_allclose(resumed.positions_final_A, reference.positions_final_A,
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(resumed.object, reference.object, rtol=0, atol=1e-5)
    np.testing.assert_allclose(resumed.error, reference.error, rtol=1e-5)


def test_resume_refuses_another_config(small, tmp_path):
    sim, dataset = small
    captured = []
    reconstruct(dataset, _config(sim), checkpoint_every=4, on_checkpoint=captured.append)
    with pytest.raises(ValueError, match="different config"):
        reconstruct(dataset, _config(sim, seed=7), resume_from=captured[0])


def test_results_store_opens_with_zarr(small, tmp_path):
    sim, dataset = small
    result = reconstruct(dataset, _config(sim))
    path = write_results(result, tmp_path / "out.zarr", attrs={"dataset_sha256": "abc"})
    group = zarr.open_group(str(path), mode="r")
    for key in RESULT_KEYS:
        assert key in group, key
    assert group["object"].dtype == np.complex64
    np.testing.assert_array_equal(group["positions/final"][...], result.positions_final_A)
    assert group["positions/history/stage2"].shape == (dataset.n_positions, 2)
    assert group.attrs["dataset_sha256"] == "abc"
    assert group.attrs["config"]["schedule"].items() >= SCHEDULE.items()
    assert group.attrs["completed"] is True
    # writing again replaces the group whole and leaves no temporary siblings behind
    write_results(result, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.zarr"]


def test_checkpoint_survives_a_save_killed_between_its_renames(small, tmp_path):
    """A kill after the old checkpoint was moved aside but before the new one arrived leaves
    only the old one; ``load`` must still find it (and a later save must clean up)."""
    sim, dataset = small
    captured = []
    reconstruct(dataset, _config(sim), checkpoint_every=4, on_checkpoint=captured.append)
    path = tmp_path / "checkpoint"
    captured[0].save(path)
    path.rename(tmp_path / ".checkpoint.old")  # the state between the two renames
    (tmp_path / ".checkpoint.tmp-dead").mkdir()  # a half-written save
    assert Checkpoint.exists(path)
    assert Checkpoint.load(path).next_iteration == captured[0].next_iteration
    captured[1].save(path)
    assert Checkpoint.load(path).next_iteration == captured[1].next_iteration
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint"]
