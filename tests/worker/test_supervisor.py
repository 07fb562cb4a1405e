"""The supervisor runs real jobs in child processes: results, progress, cancel, kills, errors.

The cancel test runs on both store backends (PostgreSQL: a real throw-away server).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import signal
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
import zarr
from _jobkit import FAST, add_ready_dataset, running_supervisor, wait_for
from PIL import Image

from icgd_core.results import RESULT_KEYS
from worker.store import ErrorKind, JobStatus, JobStore, open_store
from worker.supervisor import describe_exit

LONG = 100_000  # iterations: a job that only ends when it is cancelled or killed
STAGES = ["calibration", "stage1", "stage2", "stage3", "stage4"]


@pytest.fixture
def db(tmp_path: Path):
    opened = open_store(f"sqlite://{tmp_path / 'jobs.db'}")
    yield opened
    opened.close()


def _url(store: JobStore) -> str:
    return f"sqlite://{store.path}"


def _iteration(store: JobStore, job_id: str) -> int:
    job = store.get_job(job_id)
    return -1 if job is None else (job.progress.get("iteration") or -1)


def _status(store: JobStore, job_id: str, *wanted: JobStatus):
    job = store.get_job(job_id)
    return job if job.status in wanted else None


def _iterating(store: JobStore, job_id: str, attempt: int) -> bool:
    """Whether the child of `attempt` runs iterations (its own progress, not an older one)."""
    job = store.get_job(job_id)
    return (
        job.status == JobStatus.RUNNING
        and job.attempt == attempt
        and ": iteration " in (job.progress.get("message") or "")
    )


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_job_runs_to_success_with_results_previews_and_progress(db, tiny_data, tmp_path):
    config = tiny_data.config(300)
    job = db.create_job("alice", add_ready_dataset(db, tiny_data.path), config)
    seen: list[tuple[float, dict]] = []  # (when first seen, progress document)
    with running_supervisor(_url(db), tmp_path / "storage") as supervisor:
        while (now := db.get_job(job.id)).status in ("queued", "running"):
            if not seen or seen[-1][1] != now.progress:
                seen.append((time.monotonic(), now.progress))
            time.sleep(0.01)
        wait_for("the child to be reaped", lambda: supervisor.running() == {}, 30)
    done = db.get_job(job.id)
    assert done.status is JobStatus.SUCCEEDED, done.error
    assert done.attempt == 1

    # Progress: stored at most once per heartbeat, while iterations run faster than that.
    iterating = [(t, p) for t, p in seen if 0 < p["progress"] < 1 and "iteration" in p["message"]]
    assert len(iterating) >= 3
    assert np.diff([t for t, _ in iterating]).min() >= 0.8 * FAST.heartbeat_s
    assert max(np.diff([p["iteration"] for _, p in iterating])) > 1
    assert all(p["stage"] in STAGES for _, p in iterating)
    assert all(p["eta_s"] is None or p["eta_s"] >= 0 for _, p in iterating)

    final = done.progress
    assert final["progress"] == 1.0
    assert [s["name"] for s in final["stages"]] == STAGES
    assert all(s["status"] == "done" for s in final["stages"])
    sched = config["schedule"]
    expected_totals = [
        1,
        sched["A"],
        sched["B"] - sched["A"],
        sched["C"] - sched["B"],
        sched["final"],
    ]
    assert [s["iterations_total"] for s in final["stages"]] == expected_totals
    for stage in final["stages"]:
        assert datetime.fromisoformat(stage["started"]) <= datetime.fromisoformat(stage["finished"])
    assert math.isfinite(final["stages"][-1]["metrics"]["error"])

    # Results: a zarr v3 group with every key, written atomically into the job folder.
    job_dir = tmp_path / "storage" / "jobs" / job.id
    assert Path(done.result_path) == job_dir / "results.zarr"
    group = zarr.open_group(done.result_path, mode="r")
    for key in RESULT_KEYS:
        assert group[key].shape is not None
    assert group.attrs["job_id"] == job.id
    assert group.attrs["completed"] is True
    assert group["metrics/error"].shape == (300,)
    assert not (job_dir / "checkpoint").exists()  # removed once the job succeeded
    for name in ("phase", "amplitude", "probe", "positions", "error"):
        with Image.open(job_dir / "previews" / f"{name}.png") as png:
            assert png.format == "PNG"
            assert min(png.size) >= 8
    assert (job_dir / "logs" / "attempt-1.log").stat().st_size > 0


def test_cancel_stops_a_running_job_and_keeps_partial_results(
    store, store_url, tiny_data, tmp_path
):
    job = store.create_job(
        "alice", add_ready_dataset(store, tiny_data.path), tiny_data.config(LONG)
    )
    with running_supervisor(store_url, tmp_path / "storage"):
        wait_for("20 iterations", lambda: _iteration(store, job.id) >= 20)
        asked = time.monotonic()
        store.request_cancel(job.id)
        done = wait_for("cancelled", lambda: _status(store, job.id, JobStatus.CANCELLED), 30)
        latency = time.monotonic() - asked
    assert latency < FAST.cancel_grace_s  # cooperative: no SIGTERM was needed
    group = zarr.open_group(done.result_path, mode="r")
    assert group.attrs["completed"] is False
    stopped_at = group.attrs["iteration"]
    assert 20 <= stopped_at < LONG
    assert group["metrics/error"].shape == (stopped_at,)
    assert (Path(done.result_path).parent / "previews" / "phase.png").exists()
    assert not (Path(done.result_path).parent / "checkpoint").exists()


def test_a_child_killed_on_its_last_attempt_fails_the_job_worker_lost(db, tiny_data, tmp_path):
    dataset = add_ready_dataset(db, tiny_data.path)
    job = db.create_job("alice", dataset, tiny_data.config(LONG), max_attempts=2)
    with running_supervisor(_url(db), tmp_path / "storage") as supervisor:
        for attempt in (1, 2):
            wait_for(
                f"attempt {attempt} iterating",
                lambda a=attempt: _iterating(db, job.id, a),
            )
            os.kill(supervisor.running()[job.id], signal.SIGKILL)  # what the OOM killer does
        failed = wait_for("failed", lambda: _status(db, job.id, JobStatus.FAILED), 30)
        wait_for("the child to be reaped", lambda: supervisor.running() == {}, 30)
    assert failed.attempt == 2
    assert failed.error.kind is ErrorKind.WORKER_LOST
    assert failed.error.detail.startswith("the job process was killed by SIGKILL (9)")
    assert "out-of-memory" in failed.error.detail
    assert "last allowed attempt (2 of 2)" in failed.error.detail


def test_an_unresponsive_child_is_terminated_then_killed_on_cancel(db, tiny_data, tmp_path):
    settings = dataclasses.replace(FAST, lease_s=10.0, cancel_grace_s=0.3, kill_grace_s=0.5)
    job = db.create_job("alice", add_ready_dataset(db, tiny_data.path), tiny_data.config(LONG))
    with running_supervisor(_url(db), tmp_path / "storage", settings=settings) as sup:
        wait_for("5 iterations", lambda: _iteration(db, job.id) >= 5)
        pid = sup.running()[job.id]
        os.kill(pid, signal.SIGSTOP)  # hung: it can neither see the cancel nor handle SIGTERM
        try:
            db.request_cancel(job.id)
            done = wait_for("cancelled", lambda: _status(db, job.id, JobStatus.CANCELLED), 20)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
    assert not _alive(pid)  # only SIGKILL ends a stopped process
    assert done.result_path is None
    assert done.finished is not None


def test_user_errors_fail_the_job_and_slots_run_jobs_side_by_side(db, tiny_data, tmp_path):
    dataset = add_ready_dataset(db, tiny_data.path)
    broken_file = tmp_path / "broken.h5"
    broken_file.write_bytes(b"this is not an HDF5 file" * 10)
    broken = add_ready_dataset(db, broken_file)
    bad_config = dict(tiny_data.config(10), mode="bogus")
    jobs = {
        "bad_config": db.create_job("alice", dataset, bad_config),
        "bad_file": db.create_job("alice", broken, tiny_data.config(10)),
        "good1": db.create_job("alice", dataset, tiny_data.config(200)),
        "good2": db.create_job("alice", dataset, tiny_data.config(200)),
    }
    most = 0
    with running_supervisor(_url(db), tmp_path / "storage", slots=2) as supervisor:
        while any(db.get_job(j.id).status in ("queued", "running") for j in jobs.values()):
            most = max(most, len(supervisor.running()))
            time.sleep(0.01)
    assert most == 2
    ended = {name: db.get_job(j.id) for name, j in jobs.items()}
    assert ended["good1"].status == ended["good2"].status == "succeeded"
    for name in ("bad_config", "bad_file"):
        assert ended[name].status is JobStatus.FAILED
        assert ended[name].error.kind is ErrorKind.USER_ERROR
    assert ended["bad_config"].error.detail.startswith("invalid config: mode:")
    assert "broken.h5" in ended["bad_file"].error.detail


def test_describe_exit_names_signals_and_codes(tmp_path):
    log = tmp_path / "a.log"
    assert describe_exit(-9, log).startswith("the job process was killed by SIGKILL (9)")
    assert "out-of-memory" in describe_exit(-9, None)
    assert "SIGSEGV" in describe_exit(-11, None)
    assert describe_exit(3, log) == (
        f"the job process exited with code 3 without recording a result; see {log}"
    )
