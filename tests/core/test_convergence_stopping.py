"""Stopping by convergence (``schedule.stopping = converged``): a stage ends when its measured
criterion holds, its count an upper bound; ``fixed`` runs the counts; a resumed run ends
bit-identical to an uninterrupted one, and a criterion that never holds runs the counts.

The run-level tests use the 16 × 16 uniform-compression simulation (noise-free) with stage 1,
3 and 4 shorter than ``min_stage_iterations``, so only stage 2 may end early. There the
positions approach the truth fast (0.098 → 0.012 Å in 30 iterations) and then drift slowly
(~3e-5 Å per iteration), which the criterion must see as progress until the drift times the
iterations left falls below ``shift_tol_A``.
"""

import json

import numpy as np
import pytest
import zarr

from icgd_core.checkpoint import Checkpoint
from icgd_core.config import ReconstructionConfig, ScheduleConfig
from icgd_core.results import write_results
from icgd_core.simulate import ErrorCase
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import Stage, reconstruct
from icgd_core.workflow_stages import (
    EntryAction,
    PositionPolicy,
    StageSpan,
    stage_table,
    track_convergence,
)
from icgd_core.workflow_types import RunLog

pytestmark = pytest.mark.slow

SCHEDULE = {"A": 10, "B": 170, "C": 190, "final": 10}
PLANNED_ENDS = {"stage1": 10, "stage2": 170, "stage3": 190, "stage4": 200}


def _config(sim, **schedule) -> ReconstructionConfig:
    data = json.loads(sim.to_config().model_dump_json())
    data["schedule"] = {**SCHEDULE, **schedule}
    data["engine"]["workers"] = 1
    return ReconstructionConfig.model_validate(data)


def _residual_A(positions_A: np.ndarray, truth_A: np.ndarray) -> float:
    """RMS distance to the truth after removing the mean translation (a gauge freedom), Å."""
    error = positions_A - truth_A
    error = error - error.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


@pytest.fixture(scope="module")
def runs(sim_compress_16):
    """The counts, and ``converged`` with its reports and a checkpoint after every iteration
    (by the iteration to run next)."""
    dataset = dataset_from_simulation(sim_compress_16)
    reports, checkpoints = [], {}
    fixed = reconstruct(dataset, _config(sim_compress_16))
    converged = reconstruct(
        dataset, _config(sim_compress_16, stopping="converged"), callback=reports.append,
        checkpoint_every=1, on_checkpoint=lambda c: checkpoints.setdefault(c.next_iteration, c),
    )
    return sim_compress_16, dataset, fixed, converged, (reports, checkpoints)


def test_fixed_runs_the_counts(runs):
    _sim, _dataset, fixed, _converged, _extra = runs
    assert fixed.stage_ends == PLANNED_ENDS
    assert fixed.stopped_early == {}
    assert len(fixed.error) == 200


def test_converged_ends_earlier_at_the_accuracy_of_the_counts(runs):
    """Stage 2 ends early, and the positions end within ``shift_tol_A`` of where the full
    counts take them: the criterion stops only when the drift kept to the bound would move
    them by less than that."""
    sim, _dataset, fixed, converged, _extra = runs
    tolerance_A = ScheduleConfig().shift_tol_A
    ends = converged.stage_ends
    assert set(converged.stopped_early) == {"stage2"}
    assert PLANNED_ENDS["stage1"] + 20 <= ends["stage2"] < PLANNED_ENDS["stage2"]
    # the later stages run their full lengths after the early boundary
    assert ends["stage3"] - ends["stage2"] == 20
    assert ends["stage4"] - ends["stage3"] == 10
    assert len(converged.error) == ends["stage4"] < len(fixed.error)
    truth = sim.positions_true_A
    start = _residual_A(converged.positions_calibrated_A, truth)
    at_counts = _residual_A(fixed.positions_final_A, truth)
    at_convergence = _residual_A(converged.positions_final_A, truth)
    assert at_counts < 0.1 * start  # the problem is solved by both
    assert abs(at_convergence - at_counts) < tolerance_A


def test_progress_reports_bounds_and_the_early_end(runs):
    """``iterations_total`` / ``stage_iterations_total`` are upper bounds until a stage ends;
    the report at the early end says why, with the measured value against its threshold."""
    _sim, _dataset, _fixed, converged, (reports, _checkpoints) = runs
    iterative = [r for r in reports if r.stage is not Stage.CALIBRATION]
    ends = converged.stage_ends
    assert [r.iteration for r in iterative] == list(range(ends["stage4"]))
    first_stage2 = next(r for r in iterative if r.stage is Stage.STAGE2)
    assert first_stage2.iterations_total == 200
    assert first_stage2.stage_iterations_total == 160
    (ended,) = [r for r in iterative if r.message and "ended after" in r.message]
    assert ended.iteration == ends["stage2"] - 1
    assert ended.stage is Stage.STAGE2
    assert "schedule.shift_tol_A = 0.001" in ended.message
    assert converged.stopped_early["stage2"] in ended.message
    assert ended.stage_iterations_total == ended.stage_iteration == ends["stage2"] - 10
    assert all(r.iterations_total == ends["stage4"] for r in iterative[ended.iteration:])
    assert all(1 <= r.stage_iteration <= r.stage_iterations_total for r in iterative)


def test_results_record_the_realised_boundaries(runs, tmp_path):
    _sim, _dataset, _fixed, converged, _extra = runs
    group = zarr.open_group(str(write_results(converged, tmp_path / "out.zarr")), mode="r")
    assert group.attrs["stage_ends"] == converged.stage_ends
    assert group.attrs["stopped_early"] == converged.stopped_early
    assert group.attrs["config"]["schedule"]["stopping"] == "converged"


def test_resume_after_an_early_end_is_bit_identical(runs, tmp_path):
    """Resumed in stage 3, after stage 2 ended early, from a checkpoint read back from disk:
    the run keeps the boundary it reached and ends bit for bit as the uninterrupted one."""
    sim, dataset, _fixed, converged, (_reports, checkpoints) = runs
    at = converged.stage_ends["stage2"] + 5
    loaded = Checkpoint.load(checkpoints[at].save(tmp_path / "checkpoint"))
    assert loaded.log.stage_ends == {k: converged.stage_ends[k] for k in ("stage1", "stage2")}
    resumed = reconstruct(dataset, _config(sim, stopping="converged"), resume_from=loaded)
    assert resumed.stage_ends == converged.stage_ends
    assert resumed.stopped_early == converged.stopped_early
    assert resumed.error == converged.error
    assert resumed.position_update_rms_A == converged.position_update_rms_A
    for name in ("positions_final_A", "object", "probe"):
        np.testing.assert_array_equal(getattr(resumed, name), getattr(converged, name))
    for name, shifts in converged.shifts.items():
        np.testing.assert_array_equal(resumed.shifts[name], shifts)


def test_resume_mid_block_is_bit_identical(runs, tmp_path):
    """Resumed inside stage 2 between two convergence tests: the marks and block rates read
    back exactly, and the run stops where the uninterrupted one did."""
    sim, dataset, _fixed, converged, (_reports, checkpoints) = runs
    end = converged.stage_ends["stage2"]  # at a test: the blocks end every 10 from 11
    checkpoint = checkpoints[end - 5]
    assert checkpoint.log.step_A is not None
    assert len(checkpoint.log.block_rates_A) >= 2
    loaded = Checkpoint.load(checkpoint.save(tmp_path / "checkpoint"))
    for name in ("mark_A", "step_A"):
        np.testing.assert_array_equal(getattr(loaded.log, name), getattr(checkpoint.log, name))
    assert loaded.log.mark_iteration == checkpoint.log.mark_iteration == end - 10
    assert loaded.log.block_rates_A == checkpoint.log.block_rates_A
    assert loaded.log.stage_ends == {"stage1": 10}
    resumed = reconstruct(dataset, _config(sim, stopping="converged"), resume_from=loaded)
    assert resumed.stage_ends == converged.stage_ends
    assert resumed.error == converged.error
    np.testing.assert_array_equal(resumed.positions_final_A, converged.positions_final_A)


def test_a_criterion_never_met_runs_the_counts_bit_identical(make_simulation):
    """Thresholds no run reaches, tested at every block end: every stage runs to its bound,
    exactly as ``fixed`` (an 8 × 8 scan; stages long enough for each criterion's tests)."""
    sim = make_simulation(ErrorCase.COMPRESS, scan_shape=(8, 8), detector_px=32)
    dataset = dataset_from_simulation(sim)
    short = {"A": 12, "B": 44, "C": 76, "final": 12}
    fixed = reconstruct(dataset, _config(sim, **short))
    never = reconstruct(dataset, _config(
        sim, **short, stopping="converged", error_decrease=1e-9, shift_tol_A=1e-9,
        min_stage_iterations=1,
    ))
    assert never.stage_ends == {"stage1": 12, "stage2": 44, "stage3": 76, "stage4": 88}
    assert never.stopped_early == {}
    assert never.error == fixed.error
    for name in ("positions_final_A", "object", "probe"):
        np.testing.assert_array_equal(getattr(never, name), getattr(fixed, name))


# -- the stage table and the criterion on synthetic inputs ------------------------------------

def test_stage_table_chains_the_realised_ends(sim_compress_16):
    config = _config(sim_compress_16, stopping="converged")
    planned = [(s.stage.value, s.first, s.end) for s in stage_table(config)]
    assert planned == [("stage1", 0, 10), ("stage2", 10, 170), ("stage3", 170, 190),
                       ("stage4", 190, 200)]
    early = [(s.stage.value, s.first, s.end)
             for s in stage_table(config, {"stage1": 10, "stage2": 60})]
    assert early == [("stage1", 0, 10), ("stage2", 10, 60), ("stage3", 60, 80),
                     ("stage4", 80, 90)]
    with pytest.raises(ValueError, match="stage2 cannot end at iteration 200"):
        stage_table(config, {"stage1": 10, "stage2": 200})


def _drifting_run(drift_A: float, noise_A: float, iterations: int, rng) -> list[np.ndarray]:
    """Positions ``(N, 2)`` of a 32 × 32 scan after each iteration: a steady drift of
    ``drift_A`` Å per iteration (a stretch, no common translation) plus an independent jitter
    of ``noise_A`` Å per axis every iteration."""
    axis = np.arange(32.0)
    grid = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    direction = grid - grid.mean(axis=0)
    direction /= np.sqrt(np.mean(np.sum(direction**2, axis=1)))  # unit RMS
    return [grid + drift_A * (t + 1) * direction + noise_A * rng.standard_normal(grid.shape)
            for t in range(iterations)]


def _track(positions, schedule: ScheduleConfig, span: StageSpan, errors=None):
    log, reasons = RunLog(), []
    for t, p in enumerate(positions):
        log = log.recorded(1.0 if errors is None else errors[t], 0.0)
        log, reason = track_convergence(span, log, schedule, p)
        reasons.append(reason)
    return log, reasons


@pytest.mark.parametrize(("drift_A", "noise_A"), [(2e-4, 0.0), (2e-4, 1e-3), (0.0, 1e-3)])
def test_the_drift_estimate_recovers_a_known_drift_through_jitter(drift_A, noise_A):
    """The drift rate per block is the synthetic one, whatever jitter rides on it; a block's
    plain net rate, ``√(drift² + 2σ²/window²)``, would read the jitter as drift."""
    schedule = ScheduleConfig(stopping="converged", min_stage_iterations=10**6)
    span = StageSpan(Stage.STAGE2, 0, 10**6, EntryAction.NONE, PositionPolicy.CONSTRAINED)
    log, _ = _track(_drifting_run(drift_A, noise_A, 1001, np.random.default_rng(4)),
                    schedule, span)
    rates = np.asarray(log.block_rates_A)
    assert len(rates) == 99
    tolerance = 3e-5  # Å/iteration, over 99 blocks of 1024 positions
    assert abs(rates.mean() - drift_A) < tolerance
    naive = np.sqrt(drift_A**2 + 2 * noise_A**2 / schedule.window**2)
    assert noise_A == 0 or naive - drift_A > tolerance


def test_a_steady_drift_runs_to_the_bound_and_a_still_run_stops():
    """Drift × iterations left at or above ``shift_tol_A`` at one of two tests in a row: no
    stop, to the bound; positions that only jitter stop at the second test after
    ``min_stage_iterations``."""
    schedule = ScheduleConfig(stopping="converged")
    span = StageSpan(Stage.STAGE3, 0, 200, EntryAction.NONE, PositionPolicy.PLAIN)
    rng = np.random.default_rng(5)
    # 1e-4 Å/iteration: with 19 iterations left 1.9 mÅ to come, with 9 left (the last test,
    # at 191) 0.9 mÅ, but the test before it was above
    _, reasons = _track(_drifting_run(1e-4, 0.0, 199, rng), schedule, span)
    assert all(r is None for r in reasons)
    _, reasons = _track(_drifting_run(0.0, 1e-4, 199, rng), schedule, span)
    stops = [i + 1 for i, r in enumerate(reasons) if r is not None]
    assert stops[0] == 31  # blocks end at 11, 21, 31: rates at 21 and 31, both below
    assert "below schedule.shift_tol_A = 0.001 Å" in reasons[30]


@pytest.mark.parametrize(("decay", "stop"), [(0.005, 21), (0.02, None)])
def test_fixed_positions_stop_when_the_error_flattens(decay, stop):
    """An error falling by ``decay`` of itself per iteration: its mean relative decrease over a
    block, ``((1 + decay)^window − 1) / window``, is 0.51 % (below the 1 % default: the stop
    at the first test after ``min_stage_iterations``) or 2.2 % (never)."""
    schedule = ScheduleConfig(stopping="converged")
    span = StageSpan(Stage.STAGE1, 0, 100, EntryAction.NONE, PositionPolicy.FIXED)
    errors = [0.1 * (1 + decay) ** -t for t in range(99)]
    still = [np.zeros((4, 2))] * 99
    _, reasons = _track(still, schedule, span, errors)
    stops = [i + 1 for i, r in enumerate(reasons) if r is not None]
    assert (stops[0] if stops else None) == stop
    if stop is not None:
        assert "below schedule.error_decrease = 0.01" in reasons[stop - 1]
