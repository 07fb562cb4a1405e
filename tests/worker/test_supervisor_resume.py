"""Stopped or lost jobs resume from their checkpoint and end as if never interrupted."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
import zarr
from _jobkit import add_ready_dataset, child_pids, reference_run, running_supervisor, wait_for

from worker.store import JobStatus, open_store

TOTAL = 300  # iterations: a few seconds, long enough to be interrupted in the middle
LONG = 100_000  # a job that ends only when it is cancelled


@pytest.fixture(scope="module")
def reference(tiny_data):
    """The uninterrupted run both tests must reproduce."""
    return reference_run(tiny_data, tiny_data.config(TOTAL))


@pytest.fixture
def store(tmp_path: Path):
    opened = open_store(f"sqlite://{tmp_path / 'jobs.db'}")
    yield opened
    opened.close()


def _worker_process(url: str, storage: Path, lease_s: float, checkpoint_every: int):
    """`python -m worker` as an operator starts it; its log goes to `storage/../worker.log`."""
    storage.mkdir(parents=True, exist_ok=True)
    with open(storage.parent / "worker.log", "ab") as log:
        return subprocess.Popen(
            [
                sys.executable,
                "-m",
                "worker",
                "--db",
                url,
                "--storage",
                str(storage),
                "--slots",
                "1",
                "--lease-s",
                str(lease_s),
                "--checkpoint-every",
                str(checkpoint_every),
                "--poll-s",
                "0.1",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
        )


def _iteration(store, job_id: str) -> int:
    return store.get_job(job_id).progress.get("iteration") or -1


def _assert_same_result(path: str, reference) -> None:
    group = zarr.open_group(path, mode="r")
    assert group.attrs["completed"] is True
    np.testing.assert_array_equal(group["metrics/error"][...], np.asarray(reference.error))
    np.testing.assert_array_equal(group["object"][...], reference.object)
    np.testing.assert_array_equal(group["positions/final"][...], reference.positions_final_A)


def test_sigterm_checkpoints_and_releases_then_the_job_resumes(store, tiny_data, tmp_path):
    url = f"sqlite://{store.path}"
    storage = tmp_path / "storage"
    job = store.create_job(
        "alice", add_ready_dataset(store, tiny_data.path), tiny_data.config(LONG)
    )
    worker = _worker_process(url, storage, lease_s=10, checkpoint_every=0)
    try:
        wait_for("40 iterations", lambda: _iteration(store, job.id) >= 40)
        worker.send_signal(signal.SIGTERM)
        worker.wait(timeout=60)
    finally:
        if worker.poll() is None:
            worker.kill()
            worker.wait()
    assert worker.returncode == 0, (tmp_path / "worker.log").read_text()
    released = store.get_job(job.id)
    assert (released.status, released.worker_id, released.attempt) == ("queued", None, 0)
    state = json.loads((storage / "jobs" / job.id / "checkpoint" / "state.json").read_text())
    saved_at = state["next_iteration"]
    assert saved_at >= 40  # saved on the way out: there are no periodic checkpoints
    before = {s["name"]: s for s in released.progress["stages"]}
    assert before["stage1"]["status"] == "done"

    with running_supervisor(url, storage):
        wait_for("progress after the resume", lambda: _iteration(store, job.id) > saved_at)
        store.request_cancel(job.id)
        done = wait_for(
            "cancelled",
            lambda: store.get_job(job.id).status == "cancelled" and store.get_job(job.id),
            60,
        )
    assert done.attempt == 1  # the release did not use up an attempt
    log = (storage / "jobs" / job.id / "logs" / "attempt-1.log").read_text()
    assert f"resuming from the checkpoint at iteration {saved_at}" in log
    after = {s["name"]: s for s in done.progress["stages"]}
    assert after["stage1"]["started"] == before["stage1"]["started"]  # history kept
    assert zarr.open_group(done.result_path, mode="r").attrs["iteration"] > saved_at


def test_a_killed_worker_loses_the_lease_and_the_job_resumes_elsewhere(
    store, tiny_data, tmp_path, reference
):
    url = f"sqlite://{store.path}"
    storage = tmp_path / "storage"
    job = store.create_job(
        "alice", add_ready_dataset(store, tiny_data.path), tiny_data.config(TOTAL)
    )
    worker = _worker_process(url, storage, lease_s=2, checkpoint_every=20)
    checkpoint = storage / "jobs" / job.id / "checkpoint" / "state.json"
    try:
        wait_for("a checkpoint", checkpoint.exists)
        children = child_pids(worker.pid)
        assert len(children) == 1
        os.kill(children[0], signal.SIGKILL)  # the whole host goes down: child and supervisor
        worker.kill()
    finally:
        worker.kill()
        worker.wait()
    lost = store.get_job(job.id)
    assert (lost.status, lost.attempt) == ("running", 1)  # nobody knows yet
    saved_at = json.loads(checkpoint.read_text())["next_iteration"]

    with running_supervisor(url, storage):
        done = wait_for(
            "success",
            lambda: (
                store.get_job(job.id).status in ("succeeded", "failed") and store.get_job(job.id)
            ),
            120,
        )
    assert done.status is JobStatus.SUCCEEDED, done.error
    assert done.attempt == 2
    log = (storage / "jobs" / job.id / "logs" / "attempt-2.log").read_text()
    assert "resuming from the checkpoint at iteration" in log
    resumed_at = int(log.split("resuming from the checkpoint at iteration ")[1].split()[0])
    assert resumed_at >= saved_at
    assert resumed_at % 20 == 0
    _assert_same_result(done.result_path, reference)


def test_a_killed_job_process_is_requeued_and_resumes_from_its_checkpoint(
    store, tiny_data, tmp_path, reference
):
    url = f"sqlite://{store.path}"
    storage = tmp_path / "storage"
    job = store.create_job(
        "alice", add_ready_dataset(store, tiny_data.path), tiny_data.config(TOTAL)
    )
    checkpoint = storage / "jobs" / job.id / "checkpoint" / "state.json"
    seen = []
    with running_supervisor(url, storage) as supervisor:  # FAST: a checkpoint every 10
        wait_for(
            "stage 2 past a checkpoint",
            lambda: (
                store.get_job(job.id).progress.get("stage") == "stage2"
                and _iteration(store, job.id) >= 30
                and checkpoint.exists()
            ),
        )
        killed_at = datetime.now(UTC)
        os.kill(supervisor.running()[job.id], signal.SIGKILL)  # kill -9, or the OOM killer
        saved_at = json.loads(checkpoint.read_text())["next_iteration"]
        while (now := store.get_job(job.id)).status in ("queued", "running"):
            ours = now.attempt == 2 and ": iteration " in (now.progress.get("message") or "")
            if ours and now.status == "running" and now.progress not in seen:
                seen.append(now.progress)  # written by the second attempt's own iterations
            time.sleep(0.01)
    done = store.get_job(job.id)
    assert done.status is JobStatus.SUCCEEDED, done.error
    assert done.attempt == 2  # the kill used up one attempt; the job table says so
    assert saved_at >= 30
    log = (storage / "jobs" / job.id / "logs" / "attempt-2.log").read_text()
    assert f"resuming from the checkpoint at iteration {saved_at}" in log

    # The second attempt's progress never went back to an iteration before the checkpoint.
    assert len(seen) >= 2
    assert min(p["iteration"] for p in seen) >= saved_at - 1
    assert {p["stage"] for p in seen} <= {"stage2", "stage3", "stage4"}
    # The history of the stages done before the kill is the first attempt's.
    stages = {s["name"]: s for s in done.progress["stages"]}
    for name in ("calibration", "stage1"):
        assert datetime.fromisoformat(stages[name]["finished"]) < killed_at
    assert datetime.fromisoformat(stages["stage2"]["started"]) < killed_at
    _assert_same_result(done.result_path, reference)  # as if never interrupted
