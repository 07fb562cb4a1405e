"""The progress document: stages, fraction, ETA, and what survives a resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from icgd_core.config import ReconstructionConfig, example_config
from worker._protocol import SPEC_ENV, ChildExit, ChildSpec
from worker.child import stage_specs
from worker.progress import ProgressTracker, StageSpec

STAGES = [
    StageSpec("calibration", "calibration", 1),
    StageSpec("stage1", "stage 1", 2),
    StageSpec("stage2", "stage 2", 4),
]


class _Clock:
    """A settable clock (seconds since the epoch)."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_reports_move_through_the_stages_with_fraction_and_eta() -> None:
    clock = _Clock(1_700_000_000.0)
    tracker = ProgressTracker(STAGES, 6, clock=clock)
    tracker.report("calibration", 1, 0, float("nan"), 0.3)
    doc = tracker.document()
    assert (doc["stage"], doc["progress"], doc["error"]) == ("calibration", 0.0, None)
    assert [s["status"] for s in doc["stages"]] == ["done", "pending", "pending"]
    clock.t += 10
    tracker.report("stage1", 1, 0, 0.5, 0.0)
    clock.t += 2  # 2 s per iteration from here on
    tracker.report("stage1", 2, 1, 0.4, 0.0)
    doc = tracker.document()
    assert doc["progress"] == pytest.approx(2 / 6)
    assert doc["eta_s"] == pytest.approx(2.0 * 4)
    assert doc["stages"][1]["status"] == "done"  # 2 of 2 iterations
    clock.t += 2
    tracker.report("stage2", 1, 2, 0.3, 0.05)
    doc = tracker.document()
    assert [s["status"] for s in doc["stages"]] == ["done", "done", "running"]
    assert doc["stages"][2]["metrics"] == {"error": 0.3, "position_update_rms_A": 0.05}
    assert doc["stages"][2]["started"] == "2023-11-14T22:13:34Z"
    assert doc["message"] == "stage 2: iteration 1 of 4"
    assert (doc["iteration"], doc["iterations_total"]) == (2, 6)
    json.dumps(doc, allow_nan=False)  # stored as strict JSON


def test_complete_and_version() -> None:
    tracker = ProgressTracker(STAGES, 6, clock=_Clock(0.0))
    v0 = tracker.version
    tracker.set_message("loading dataset")
    assert tracker.version == v0 + 1
    assert tracker.document()["message"] == "loading dataset"
    tracker.complete()
    doc = tracker.document()
    assert (doc["progress"], doc["eta_s"], doc["message"]) == (1.0, 0.0, "done")
    assert all(s["status"] == "done" for s in doc["stages"])
    with pytest.raises(ValueError, match="unknown stage 'stage9'"):
        tracker.report("stage9", 1, 0, 0.1, 0.1)


def test_a_resumed_run_keeps_the_finished_stages() -> None:
    first = ProgressTracker(STAGES, 6, clock=_Clock(100.0))
    first.report("calibration", 1, 0, None, None)
    first.report("stage1", 2, 1, 0.4, 0.0)
    stored = json.loads(json.dumps(first.document()))
    resumed = ProgressTracker(STAGES, 6, previous=stored, clock=_Clock(500.0))
    doc = resumed.document()
    assert doc["stages"][1]["started"] == stored["stages"][1]["started"]
    assert doc["stages"][1]["status"] == "done"
    assert doc["progress"] == pytest.approx(2 / 6)
    other = [StageSpec("stage1", "stage 1", 3)]  # another schedule: nothing is carried over
    assert ProgressTracker(other, 3, previous=stored).document()["stages"][0]["started"] is None


def test_stage_specs_follow_the_schedule_and_mode() -> None:
    base = example_config().model_dump(mode="json")
    base["schedule"] = {"A": 2, "B": 5, "C": 9, "final": 3}
    specs, total = stage_specs(ReconstructionConfig.model_validate(base))
    assert [(s.name, s.iterations_total) for s in specs] == [
        ("calibration", 1),
        ("stage1", 2),
        ("stage2", 3),
        ("stage3", 4),
        ("stage4", 3),
    ]
    assert total == 12
    no_hpf = dict(base, hpf={"enabled": False}, calibration={"enabled": False})
    specs, total = stage_specs(ReconstructionConfig.model_validate(no_hpf))
    assert [s.name for s in specs] == ["stage1", "stage2", "stage4"]
    assert total == 8


def test_child_spec_round_trip_and_errors() -> None:
    spec = ChildSpec("sqlite:///x.db", "/s", "j", "w", 60.0, 1.0, 50)
    assert ChildSpec.from_json(spec.to_json()) == spec
    with pytest.raises(ValueError, match="not JSON"):
        ChildSpec.from_json("{")
    with pytest.raises(ValueError, match="wrong fields"):
        ChildSpec.from_json('{"store_url": "x"}')
    with pytest.raises(ValueError, match="lease_s"):
        ChildSpec.from_json(spec.to_json().replace("60.0", "-1"))


def test_the_child_refuses_to_start_without_a_spec() -> None:
    env = {k: v for k, v in os.environ.items() if k != SPEC_ENV}
    done = subprocess.run(
        [sys.executable, "-m", "worker.child"], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == ChildExit.BAD_SPEC
    assert SPEC_ENV in done.stderr
