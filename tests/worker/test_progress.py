"""The progress record: stages, fraction, ETA, what survives a resume, and how often it is
stored (on a fake clock: no test here depends on how fast the machine is)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import pytest

from icgd_core.config import ReconstructionConfig, example_config
from icgd_core.workflow_types import Stage
from worker._protocol import SPEC_ENV, SYSTEM_CLOCK, ChildExit, ChildSpec
from worker.child import stage_specs
from worker.progress import ProgressThrottle, ProgressTracker, StageSpec
from worker.store import ProgressRecord, StageStatus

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


class _Monotonic:
    """A `Clock` whose time moves only by `sleep`/`wait` (or by hand)."""

    def __init__(self) -> None:
        self.t = 0.0

    def monotonic(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += seconds

    def wait(self, event: threading.Event, seconds: float) -> bool:
        if not event.is_set():
            self.t += seconds
        return event.is_set()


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
    assert ProgressRecord.from_json(json.loads(json.dumps(doc))) == tracker.record()
    assert [s.title for s in tracker.record().stages] == ["calibration", "stage 1", "stage 2"]
    assert tracker.record().current().status is StageStatus.RUNNING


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
    damaged = ProgressTracker(STAGES, 6, previous={"stages": "?"}).record()  # history lost only
    assert (damaged.progress, damaged.stages[1].status) == (0.0, StageStatus.PENDING)


def test_the_throttle_stores_new_documents_at_most_once_per_interval() -> None:
    clock = _Monotonic()
    tracker = ProgressTracker(STAGES, 96, clock=_Clock(0.0))
    throttle = ProgressThrottle(tracker, 1.0, clock=clock)
    stored: list[tuple[float, int, ProgressRecord]] = []  # (clock time, version, record)

    def beat() -> None:  # what the heartbeat does every 0.25 s (it renews the lease as well)
        taken = throttle.take()
        if taken is not None:
            stored.append((clock.monotonic(), *taken))
            throttle.stored(taken[0])

    tracker.set_message("loading dataset")
    beat()  # the first document goes out at once
    assert [(t, d.message) for t, _, d in stored] == [(0.0, "loading dataset")]
    for i in range(96):  # an iteration every 1/16 s, a beat every 4 iterations (exact floats)
        clock.sleep(1 / 16)
        tracker.report("stage2", i + 1, i, 1.0 / (i + 1), 0.01)
        if i % 4 == 3:
            beat()
    times = [t for t, _, _ in stored]
    assert times == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]  # one per second, not one per beat
    assert [d.iteration for _, _, d in stored[1:]] == [15, 31, 47, 63, 79, 95]
    versions = [v for _, v, _ in stored]
    assert versions == sorted(set(versions))
    assert throttle.take() is None  # within the interval
    clock.sleep(1.0)
    assert throttle.take() is None  # nothing new since the one stored at 6 s
    assert throttle.due_in_s() == 0.0


def test_the_throttle_stores_nothing_unchanged_retries_failures_and_can_be_forced() -> None:
    clock = _Monotonic()
    tracker = ProgressTracker(STAGES, 6, clock=_Clock(0.0))
    throttle = ProgressThrottle(tracker, 1.0, clock=clock)
    version, _ = throttle.take()
    throttle.stored(version)
    assert throttle.due_in_s() == pytest.approx(1.0)
    clock.sleep(5.0)
    assert throttle.take() is None  # nothing new: nothing to store, however long it has been
    tracker.set_message("writing results")
    taken = throttle.take()
    assert taken is not None
    assert taken[1].message == "writing results"
    assert throttle.take() == taken  # not marked stored (the write failed): offered again
    throttle.stored(taken[0])
    tracker.complete()
    assert throttle.take() is None  # too soon after the last one...
    forced = throttle.take(force=True)  # ...unless it is the job's last beat
    assert forced is not None
    assert forced[1].progress == 1.0
    throttle.stored(forced[0])
    assert throttle.take(force=True) is None
    with pytest.raises(ValueError, match="interval_s"):
        ProgressThrottle(tracker, 0.0)


def test_the_system_clock_waits_on_events() -> None:
    event = threading.Event()
    event.set()
    assert SYSTEM_CLOCK.wait(event, 60.0) is True  # returns at once: the event is set
    assert SYSTEM_CLOCK.wait(threading.Event(), 0.0) is False
    SYSTEM_CLOCK.sleep(-1.0)  # a negative interval is no interval
    assert SYSTEM_CLOCK.monotonic() <= SYSTEM_CLOCK.monotonic()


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
    assert [s.title for s in specs] == [s.display_title for s in Stage]  # the workflow's titles
    comparison = dict(base, mode="gd")
    specs, _ = stage_specs(ReconstructionConfig.model_validate(comparison))
    assert [s.title for s in specs][2:4] == ["stage 2: plain GD", "stage 3: plain GD"]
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
