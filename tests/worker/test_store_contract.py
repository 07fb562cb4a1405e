"""The job-store contract, checked on SQLite and on a real PostgreSQL server."""

from __future__ import annotations

import threading
import time
from datetime import UTC, datetime, timedelta

import pytest

from worker.store import (
    ErrorKind,
    IllegalTransition,
    JobStatus,
    JobStore,
    NotFound,
    ProgressRecord,
    StageMetrics,
    StageProgress,
    StageStatus,
    StoreError,
    StoreUnavailable,
    open_store,
)

CONFIG = {"schedule": {"A": 2, "B": 4, "C": 6, "final": 2}, "mode": "icgd", "seed": 7}
FILES = [{"name": "scan.npy", "size": 1024, "sha256": "0" * 64}]
SHORT_LEASE_S = 0.15  # a lease that expires during a 0.3 s sleep


def _dataset(store: JobStore, owner: str = "alice") -> str:
    return store.create_dataset(owner, "scan", FILES, {"microscope": "ARM"}).id


def _job(store: JobStore, owner: str = "alice", **kw):
    return store.create_job(owner, _dataset(store, owner), CONFIG, {"sample": "MoS2"}, **kw)


# -- jobs: creation, reading, isolation ------------------------------------------------


def test_created_job_reads_back_queued_with_its_fields(store: JobStore) -> None:
    before = datetime.now(UTC)
    job = _job(store, max_attempts=5)
    assert job.status is JobStatus.QUEUED
    assert (job.attempt, job.max_attempts, job.worker_id, job.cancel_requested) == (
        0,
        5,
        None,
        False,
    )
    assert job.config == CONFIG
    assert job.labels == {"sample": "MoS2"}
    assert job.error is None
    assert job.created.tzinfo is not None
    assert job.created.utcoffset() == timedelta(0)
    assert abs(job.created - before) < timedelta(seconds=5)
    assert store.get_job(job.id) == job


def test_owner_isolation(store: JobStore) -> None:
    mine = _job(store, "alice")
    theirs = _job(store, "bob")
    assert store.get_job(mine.id, owner="alice") == mine
    assert store.get_job(mine.id, owner="bob") is None
    assert store.get_job("no-such-job") is None
    assert [j.id for j in store.list_jobs(owner="bob")] == [theirs.id]
    assert store.count_jobs(owner="alice") == 1
    assert store.get_dataset(mine.dataset_id, owner="bob") is None
    with pytest.raises(NotFound, match="does not exist"):  # bob cannot use alice's dataset
        store.create_job("bob", mine.dataset_id, CONFIG)
    with pytest.raises(NotFound):
        store.create_job("alice", "no-such-dataset", CONFIG)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"config": {"x": float("nan")}}, "config must be JSON"),
        ({"config": [1, 2]}, "config must be a dict"),
        ({"max_attempts": 0}, "max_attempts"),
        ({"labels": "x"}, "labels must be a dict"),
    ],
)
def test_bad_job_arguments_are_refused(store: JobStore, kwargs: dict, match: str) -> None:
    args = {"owner": "alice", "dataset_id": _dataset(store), "config": CONFIG, **kwargs}
    with pytest.raises(ValueError, match=match):
        store.create_job(**args)
    assert store.count_jobs() == 0


def test_list_jobs_pages_newest_first_and_filters_status(store: JobStore) -> None:
    ids = [_job(store).id for _ in range(7)]
    pages = [store.list_jobs(limit=3, offset=o) for o in (0, 3, 6, 9)]
    assert [len(p) for p in pages] == [3, 3, 1, 0]
    assert [j.id for p in pages for j in p] == ids[::-1]
    running = store.claim("w1", 30)  # the oldest
    store.request_cancel(ids[3])
    assert running is not None
    assert running.id == ids[0]
    assert [j.id for j in store.list_jobs(status="running")] == [ids[0]]
    assert [j.id for j in store.list_jobs(status=JobStatus.CANCELLED)] == [ids[3]]
    assert store.count_jobs(status="queued") == 5
    assert [j.id for j in store.list_jobs(status="queued", limit=2, offset=1)] == [ids[5], ids[4]]
    with pytest.raises(
        ValueError,
        match="status must be one of queued, running, succeeded, failed, cancelled; got 'finished'",
    ):
        store.list_jobs(status="finished")
    with pytest.raises(ValueError, match="limit"):
        store.list_jobs(limit=-1)
    with pytest.raises(ValueError, match="offset"):
        store.list_jobs(offset=-1)


# -- claim, heartbeat, finish -----------------------------------------------------------


def test_claim_takes_oldest_first_and_counts_attempts(store: JobStore) -> None:
    assert store.claim("w1", 30) is None
    first, second = _job(store), _job(store)
    t0 = datetime.now(UTC)
    got = store.claim("w1", 30)
    assert got is not None
    assert (got.id, got.status, got.worker_id, got.attempt) == (first.id, "running", "w1", 1)
    assert got.started is not None
    assert got.lease_expires is not None
    assert abs(got.lease_expires - (t0 + timedelta(seconds=30))) < timedelta(seconds=5)
    assert store.claim("w2", 30).id == second.id
    assert store.claim("w3", 30) is None


def test_heartbeat_renews_lease_and_stores_progress(store: JobStore) -> None:
    job = _job(store)
    claimed = store.claim("w1", 10)
    stage = StageProgress(
        "stage2", "stage 2", StageStatus.RUNNING, 3, 4, StageMetrics(0.25, 0.01), "t0", None
    )
    progress = ProgressRecord(0.5, "stage2", (stage,), "x", 3.0, 5, 10, 0.25, 0.01)
    beat = store.heartbeat(job.id, "w1", 100, progress)
    assert (beat.lease_held, beat.cancel_requested) == (True, False)
    after = store.get_job(job.id)
    assert after.progress_record == progress
    assert after.progress == progress.to_json()
    assert after.lease_expires - claimed.lease_expires > timedelta(seconds=80)
    store.heartbeat(job.id, "w1", 100)  # without progress: the last one stays
    assert store.get_job(job.id).progress_record == progress
    store.heartbeat(job.id, "w1", 100, {"progress": 0.75, "stage": "stage2"})  # its JSON
    assert store.get_job(job.id).progress_record == ProgressRecord(0.75, "stage2")


@pytest.mark.parametrize(
    ("progress", "match"),
    [
        ({"progres": 0.5}, "no field"),
        ({"progress": 2.0}, "between 0 and 1"),
        ({"stages": [{"name": "stage1", "status": "paused"}]}, "status must be one of"),
        ({"stages": [{"name": "stage1", "iteration": -1}]}, "iteration"),
        ([0.5], "must be a ProgressRecord"),
    ],
)
def test_heartbeat_refuses_what_is_not_a_progress_record(store, progress, match) -> None:
    job = _job(store)
    store.claim("w1", 10)
    before = store.get_job(job.id)
    with pytest.raises(ValueError, match=match):
        store.heartbeat(job.id, "w1", 100, progress)
    assert store.get_job(job.id) == before


def test_heartbeat_of_a_non_holder_is_refused_and_changes_nothing(store: JobStore) -> None:
    queued = _job(store)
    assert store.heartbeat(queued.id, "w1", 10).lease_held is False
    running = store.claim("w1", 10)
    before = store.get_job(running.id)
    beat = store.heartbeat(running.id, "intruder", 1000, {"progress": 1.0})
    assert beat.lease_held is False
    assert store.get_job(running.id) == before
    with pytest.raises(NotFound):
        store.heartbeat("no-such-job", "w1", 10)
    with pytest.raises(ValueError, match="lease_s"):
        store.heartbeat(running.id, "w1", float("nan"))


def test_finish_by_the_holder_only(store: JobStore) -> None:
    job = _job(store)
    with pytest.raises(IllegalTransition, match="it is queued, not running"):
        store.finish(job.id, "w1", "/r")
    store.claim("w1", 30)
    with pytest.raises(IllegalTransition, match="held by worker 'w1', not 'w2'"):
        store.finish(job.id, "w2", "/r")
    done = store.finish(job.id, "w1", "/results/x.zarr")
    assert (done.status, done.result_path, done.lease_expires) == (
        "succeeded",
        "/results/x.zarr",
        None,
    )
    assert done.finished is not None
    assert done.finished >= done.started
    with pytest.raises(IllegalTransition, match="it already succeeded"):
        store.finish(job.id, "w1", "/r")
    with pytest.raises(IllegalTransition):
        store.fail(job.id, "w1", "system_error", "late")
    assert store.heartbeat(job.id, "w1", 10).lease_held is False
    with pytest.raises(NotFound):
        store.finish("no-such-job", "w1", "/r")


def test_fail_records_kind_and_detail(store: JobStore) -> None:
    job = _job(store)
    store.claim("w1", 30)
    with pytest.raises(
        ValueError, match="kind must be one of user_error, system_error, worker_lost; got 'oops'"
    ):
        store.fail(job.id, "w1", "oops", "x")
    failed = store.fail(job.id, "w1", ErrorKind.USER_ERROR, "schedule.B must be >= schedule.A")
    assert failed.status is JobStatus.FAILED
    assert failed.error.kind is ErrorKind.USER_ERROR
    assert failed.error.detail == "schedule.B must be >= schedule.A"
    assert store.get_job(job.id).error == failed.error


# -- leases -----------------------------------------------------------------------------


def test_expired_lease_is_reclaimed_then_fails_worker_lost(store: JobStore) -> None:
    job = _job(store, max_attempts=2)
    assert store.claim("w1", SHORT_LEASE_S).attempt == 1
    assert store.reclaim_expired() == []  # not expired yet
    time.sleep(2 * SHORT_LEASE_S)
    assert store.reclaim_expired() == [job.id]
    requeued = store.get_job(job.id)
    assert (requeued.status, requeued.worker_id, requeued.attempt) == ("queued", None, 1)
    second = store.claim("w2", SHORT_LEASE_S)
    assert (second.id, second.attempt, second.worker_id) == (job.id, 2, "w2")
    assert store.heartbeat(job.id, "w1", 10).lease_held is False  # the lost worker
    with pytest.raises(IllegalTransition, match="held by worker 'w2'"):
        store.finish(job.id, "w1", "/r")
    time.sleep(2 * SHORT_LEASE_S)
    assert store.claim("w3", 30) is None  # the last attempt expired: given up, not re-run
    lost = store.get_job(job.id)
    assert lost.status is JobStatus.FAILED
    assert lost.error.kind is ErrorKind.WORKER_LOST
    assert "2 of 2" in lost.error.detail
    assert lost.finished is not None


def test_claim_takes_an_expired_job_directly(store: JobStore) -> None:
    job = _job(store)
    store.claim("w1", SHORT_LEASE_S)
    time.sleep(2 * SHORT_LEASE_S)
    again = store.claim("w2", 30)
    assert (again.id, again.attempt, again.worker_id) == (job.id, 2, "w2")


def test_a_heartbeat_keeps_the_lease_alive(store: JobStore) -> None:
    # Store-side timestamps, not sleeps: each heartbeat asks for 10 s more than the last, so
    # the stored expiry must move forward however slowly the machine runs.
    job = _job(store)
    store.claim("w1", 30)
    expires = store.get_job(job.id).lease_expires
    for extra_s in (10, 20, 30):
        assert store.heartbeat(job.id, "w1", 30 + extra_s).lease_held
        renewed = store.get_job(job.id).lease_expires
        assert renewed > expires
        expires = renewed
    assert store.reclaim_expired() == []
    assert store.get_job(job.id).worker_id == "w1"


def test_release_requeues_without_counting_the_attempt(store: JobStore) -> None:
    job = _job(store, max_attempts=1)
    store.claim("w1", 30)
    with pytest.raises(IllegalTransition):
        store.release(job.id, "w2")
    released = store.release(job.id, "w1")
    assert (released.status, released.attempt, released.worker_id) == ("queued", 0, None)
    again = store.claim("w2", 30)
    assert (again.id, again.attempt) == (job.id, 1)


# -- cancellation -----------------------------------------------------------------------


def test_cancel_a_queued_job_at_once(store: JobStore) -> None:
    job = _job(store)
    cancelled = store.request_cancel(job.id)
    assert cancelled.status is JobStatus.CANCELLED
    assert cancelled.finished is not None
    assert store.claim("w1", 30) is None  # a cancelled job is never claimed
    assert store.request_cancel(job.id) == cancelled  # idempotent
    with pytest.raises(NotFound):
        store.request_cancel("no-such-job")


def test_cancel_a_running_job_is_cooperative(store: JobStore) -> None:
    job = _job(store)
    store.claim("w1", 30)
    with pytest.raises(IllegalTransition, match="no cancellation was requested"):
        store.mark_cancelled(job.id, "w1")
    asked = store.request_cancel(job.id)
    assert (asked.status, asked.cancel_requested) == ("running", True)
    beat = store.heartbeat(job.id, "w1", 30)
    assert (beat.lease_held, beat.cancel_requested) == (True, True)
    with pytest.raises(IllegalTransition):
        store.mark_cancelled(job.id, "w2")
    done = store.mark_cancelled(job.id, "w1", "/partial.zarr")
    assert (done.status, done.result_path) == ("cancelled", "/partial.zarr")
    with pytest.raises(IllegalTransition):
        store.mark_cancelled(job.id, "w1")


def test_cancel_of_a_finished_job_is_refused(store: JobStore) -> None:
    job = _job(store)
    store.claim("w1", 30)
    store.finish(job.id, "w1", "/r")
    with pytest.raises(IllegalTransition, match="already succeeded"):
        store.request_cancel(job.id)


def test_expired_or_released_job_with_cancel_requested_ends_cancelled(store: JobStore) -> None:
    lost, leaving = _job(store), _job(store)
    store.claim("w1", SHORT_LEASE_S)
    store.claim("w2", 30)
    store.request_cancel(lost.id)
    store.request_cancel(leaving.id)
    assert store.release(leaving.id, "w2").status is JobStatus.CANCELLED
    time.sleep(2 * SHORT_LEASE_S)
    assert store.reclaim_expired() == [lost.id]
    assert store.get_job(lost.id).status is JobStatus.CANCELLED
    assert store.claim("w3", 30) is None


def test_delete_job(store: JobStore) -> None:
    job = _job(store)
    store.claim("w1", 30)
    with pytest.raises(IllegalTransition, match="cancel it first"):
        store.delete_job(job.id)
    store.finish(job.id, "w1", "/r")
    assert store.delete_job(job.id).id == job.id
    assert store.get_job(job.id) is None
    with pytest.raises(NotFound):
        store.delete_job(job.id)


def test_claims_from_threads_sharing_one_store_are_exclusive(store: JobStore) -> None:
    ids = {_job(store).id for _ in range(20)}
    claimed: list[str] = []
    lock = threading.Lock()

    def claimer(name: str) -> None:
        while (job := store.claim(name, 30)) is not None:
            with lock:
                claimed.append(job.id)
            store.finish(job.id, name, "/r")

    threads = [threading.Thread(target=claimer, args=(f"t{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(claimed) == sorted(ids)
    assert store.count_jobs(status="succeeded") == 20


# -- opening ----------------------------------------------------------------------------


def test_a_second_store_on_the_same_database_sees_the_same_jobs(store_url: str) -> None:
    with open_store(store_url) as a, open_store(store_url) as b:
        job = _job(a)
        assert b.get_job(job.id) == job
        assert b.claim("w", 30).id == job.id
        assert a.get_job(job.id).status is JobStatus.RUNNING
        a.ping()


@pytest.mark.parametrize(
    "url",
    ["sqlite://relative.db", "sqlite:///:memory:", "mysql://x/y", "sqlite:///no/such/dir/x.db"],
)
def test_bad_urls_are_refused_with_the_fix(url: str) -> None:
    with pytest.raises(StoreUnavailable, match=r"sqlite:///absolute|create it first"):
        open_store(url)


def test_closed_store_refuses_work(store_url: str) -> None:
    opened = open_store(store_url)
    opened.close()
    with pytest.raises(StoreError, match="closed"):
        opened.count_jobs()


def test_a_lost_database_connection_is_reported_then_replaced(store, store_url, raw_sql):
    _job(store)
    if store_url.startswith("sqlite"):
        import sqlite3

        from worker.store.sqlite import SQLiteJobStore

        impatient = SQLiteJobStore(store.path, busy_timeout_s=0.1)
        locker = sqlite3.connect(store.path, isolation_level=None)
        locker.execute("BEGIN EXCLUSIVE")  # another process holds the write lock
        try:
            with pytest.raises(StoreUnavailable, match="database is locked"):
                impatient.claim("w1", 30)
        finally:
            locker.execute("ROLLBACK")
            locker.close()
        assert impatient.claim("w1", 30) is not None
        impatient.close()
    else:  # the server drops every connection, as on a restart
        assert store.count_jobs() == 1  # a pooled connection exists
        raw_sql(
            store_url,
            "SELECT pg_terminate_backend(pid) FROM pg_stat_activity"
            " WHERE datname = current_database() AND pid <> pg_backend_pid()",
        )
        with pytest.raises(StoreUnavailable, match="the job database failed"):
            store.count_jobs()
        assert store.count_jobs() == 1  # the broken connection was dropped, a new one works
