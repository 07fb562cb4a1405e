"""`JobStore.requeue` (a job's process died unexpectedly), on SQLite and a real PostgreSQL."""

from __future__ import annotations

import pytest

from worker.store import ErrorKind, IllegalTransition, JobStatus, JobStore, ProgressRecord

CONFIG = {"schedule": {"A": 2, "B": 4, "C": 6, "final": 2}, "mode": "gd"}
FILES = [{"name": "scan.npy", "size": 1024, "sha256": "0" * 64}]
REASON = "the job process was killed by SIGKILL (9)"
PROGRESS = {
    "progress": 0.4,
    "stage": "stage2",
    "stages": [{"name": "stage1", "status": "done", "iteration": 2, "iterations_total": 2}],
    "message": "stage 2: iteration 3 of 4",
    "eta_s": 12.5,
}


def _job(store: JobStore, **kw):
    dataset = store.create_dataset("alice", "scan", FILES)
    return store.create_job("alice", dataset.id, CONFIG, **kw)


def test_requeue_keeps_the_attempt_and_the_progress_history(store: JobStore) -> None:
    job = _job(store, max_attempts=3)
    store.claim("w1", 30)
    store.heartbeat(job.id, "w1", 30, PROGRESS)
    queued = store.requeue(job.id, "w1", REASON)
    assert (queued.status, queued.attempt, queued.worker_id, queued.lease_expires) == (
        JobStatus.QUEUED,
        1,
        None,
        None,
    )
    assert queued.error is None
    assert queued.finished is None
    assert REASON in queued.progress["message"]
    assert "attempt 1 of 3" in queued.progress["message"]
    stored = ProgressRecord.from_json(PROGRESS)
    assert queued.progress_record == stored.with_message(queued.progress["message"])
    assert store.get_job(job.id) == queued
    again = store.claim("w2", 30)
    assert (again.id, again.attempt, again.worker_id) == (job.id, 2, "w2")
    assert again.started == queued.started  # the first start is kept


def test_requeue_on_the_last_attempt_fails_worker_lost(store: JobStore) -> None:
    job = _job(store, max_attempts=2)
    store.claim("w1", 30)
    assert store.requeue(job.id, "w1", REASON).status is JobStatus.QUEUED
    store.claim("w2", 30)
    lost = store.requeue(job.id, "w2", REASON)
    assert (lost.status, lost.attempt, lost.lease_expires) == (JobStatus.FAILED, 2, None)
    assert lost.error.kind is ErrorKind.WORKER_LOST
    assert lost.error.detail.startswith(REASON)
    assert "2 of 2" in lost.error.detail
    assert lost.finished is not None
    assert store.claim("w3", 30) is None  # given up, not run again


def test_requeue_with_a_cancel_requested_ends_cancelled(store: JobStore) -> None:
    job = _job(store)
    store.claim("w1", 30)
    store.request_cancel(job.id)
    cancelled = store.requeue(job.id, "w1", REASON)
    assert cancelled.status is JobStatus.CANCELLED
    assert cancelled.finished is not None
    assert store.claim("w2", 30) is None


def test_requeue_only_by_the_holder_of_a_running_job(store: JobStore) -> None:
    job = _job(store)
    with pytest.raises(IllegalTransition, match="it is queued, not running"):
        store.requeue(job.id, "w1", REASON)
    store.claim("w1", 30)
    with pytest.raises(IllegalTransition, match="held by worker 'w1', not 'w2'"):
        store.requeue(job.id, "w2", REASON)
    with pytest.raises(ValueError, match="reason must be a non-empty string"):
        store.requeue(job.id, "w1", "")
    unchanged = store.get_job(job.id)
    assert (unchanged.status, unchanged.worker_id, unchanged.attempt) == ("running", "w1", 1)
