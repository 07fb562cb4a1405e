"""The job-store contract, checked on SQLite and on a real PostgreSQL server."""

from __future__ import annotations

import hashlib
import threading
import time
from datetime import UTC, datetime, timedelta

import pytest

from worker.store import (
    DatasetStatus,
    ErrorKind,
    IllegalTransition,
    JobStatus,
    JobStore,
    NotFound,
    StoreError,
    StoreUnavailable,
    TokenStatus,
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
    progress = {"progress": 0.5, "stage": "stage2", "stages": [], "message": "x", "eta_s": 3.0}
    beat = store.heartbeat(job.id, "w1", 100, progress)
    assert (beat.lease_held, beat.cancel_requested) == (True, False)
    after = store.get_job(job.id)
    assert after.progress == progress
    assert after.lease_expires - claimed.lease_expires > timedelta(seconds=80)
    store.heartbeat(job.id, "w1", 100)  # without progress: the last one stays
    assert store.get_job(job.id).progress == progress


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
    with pytest.raises(IllegalTransition, match="it is succeeded"):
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


# -- datasets and uploads ---------------------------------------------------------------


def test_dataset_life_cycle(store: JobStore) -> None:
    ds = store.create_dataset("alice", "scan", FILES, {"microscope": "ARM"})
    assert (ds.status, ds.files, ds.metadata, ds.info) == (
        "uploading",
        FILES,
        {"microscope": "ARM"},
        None,
    )
    ready = store.update_dataset(ds.id, DatasetStatus.READY, info={"shape": [4, 4, 32, 32]})
    assert (ready.status, ready.info) == ("ready", {"shape": [4, 4, 32, 32]})
    assert store.get_dataset(ds.id, owner="alice") == ready
    with pytest.raises(ValueError, match="needs a reason"):
        store.update_dataset(ds.id, "invalid")
    bad = store.update_dataset(ds.id, "invalid", reason="scan shape 4x4 does not match 15 frames")
    assert bad.reason.startswith("scan shape")
    other = store.create_dataset("bob", "b", FILES)
    assert [d.id for d in store.list_datasets(owner="alice")] == [ds.id]
    assert [d.id for d in store.list_datasets()] == [other.id, ds.id]
    assert [d.id for d in store.list_datasets(status="invalid")] == [ds.id]
    with pytest.raises(NotFound):
        store.update_dataset("nope", "ready")


def test_delete_dataset_refused_while_a_job_uses_it(store: JobStore) -> None:
    job = _job(store)
    up = store.create_upload(job.dataset_id, "scan.npy", 10, None, "/tmp/u", None)
    with pytest.raises(IllegalTransition, match=f"job {job.id} still uses it"):
        store.delete_dataset(job.dataset_id)
    store.request_cancel(job.id)
    assert store.delete_dataset(job.dataset_id).id == job.dataset_id
    assert store.get_dataset(job.dataset_id) is None
    assert store.get_upload(up.id) is None  # uploads go with their dataset
    with pytest.raises(NotFound):
        store.delete_dataset(job.dataset_id)


def test_upload_offsets_compare_and_set(store: JobStore) -> None:
    ds = _dataset(store)
    expires = datetime.now(UTC) + timedelta(hours=1)
    up = store.create_upload(ds, "scan.npy", 100, "ab" * 32, "/data/u1", expires)
    assert (up.offset, up.length, up.completed) == (0, 100, None)
    assert abs(up.expires - expires) < timedelta(milliseconds=1)
    assert store.advance_upload(up.id, 0, 40) is True
    assert store.advance_upload(up.id, 0, 60) is False  # someone else already moved it
    assert store.get_upload(up.id).offset == 40
    with pytest.raises(ValueError, match="beyond the declared length 100"):
        store.advance_upload(up.id, 40, 101)
    with pytest.raises(ValueError, match="must be >= expected_offset"):
        store.advance_upload(up.id, 40, 30)
    with pytest.raises(IllegalTransition, match="40 of 100 bytes"):
        store.complete_upload(up.id)
    assert store.advance_upload(up.id, 40, 100)
    done = store.complete_upload(up.id)
    assert done.completed is not None
    assert store.advance_upload(up.id, 100, 100) is False  # complete: no more writes
    assert [u.id for u in store.list_uploads(ds)] == [up.id]
    store.delete_upload(up.id)
    assert store.get_upload(up.id) is None
    with pytest.raises(NotFound):
        store.delete_upload(up.id)


def test_concurrent_advances_from_one_offset_let_exactly_one_win(store: JobStore) -> None:
    up = store.create_upload(_dataset(store), "f", 1000, None, "/x", None)
    wins: list[bool] = []
    barrier = threading.Barrier(4)

    def advance(n: int) -> None:
        barrier.wait()
        wins.append(store.advance_upload(up.id, 0, 10 * (n + 1)))

    threads = [threading.Thread(target=advance, args=(n,)) for n in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sorted(wins) == [False, False, False, True]


def test_expired_uploads(store: JobStore) -> None:
    ds = _dataset(store)
    now = datetime.now(UTC)
    old = store.create_upload(ds, "a", 5, None, "/a", now - timedelta(minutes=1))
    store.create_upload(ds, "b", 5, None, "/b", now + timedelta(hours=1))
    store.create_upload(ds, "c", 5, None, "/c", None)
    finished = store.create_upload(ds, "d", 0, None, "/d", now - timedelta(minutes=1))
    store.complete_upload(finished.id)
    assert [u.id for u in store.expired_uploads(now)] == [old.id]
    with pytest.raises(ValueError, match="timezone-aware"):
        store.expired_uploads(datetime.now())


# -- tokens -----------------------------------------------------------------------------


def test_tokens_are_random_and_stored_hashed(store: JobStore, store_url: str, raw_sql) -> None:
    assert store.count_tokens() == 0
    first, second = store.create_token("alice"), store.create_token("alice")
    assert first != second
    assert len(first) > 40
    assert store.user_for_token(first) == "alice"
    assert store.user_for_token(second) == "alice"
    assert store.user_for_token(first + "x") is None
    assert store.user_for_token("") is None
    assert store.count_tokens() == 2
    stored = {row[0] for row in raw_sql(store_url, "SELECT hash FROM tokens")}
    assert stored == {hashlib.sha256(t.encode()).hexdigest() for t in (first, second)}
    dump = repr(raw_sql(store_url, "SELECT * FROM tokens"))
    assert first not in dump
    assert second not in dump


def test_token_ids_list_and_never_the_secret(store: JobStore, store_url: str, raw_sql) -> None:
    before = datetime.now(UTC)
    a1, a2, b = store.create_token("alice"), store.create_token("alice"), store.create_token("bob")
    listed = store.list_tokens()
    assert [t.id for t in listed] == [store.token_id(x) for x in (a1, a2, b)]  # oldest first
    assert [t.id for t in store.list_tokens("alice")] == [store.token_id(a1), store.token_id(a2)]
    assert store.list_tokens("nobody") == []
    first = listed[0]
    assert (first.user, first.expires, first.last_used, first.revoked, first.status) == (
        "alice",
        None,
        None,
        None,
        TokenStatus.LIVE,
    )
    assert first.created.utcoffset() == timedelta(0)
    assert abs(first.created - before) < timedelta(seconds=5)
    assert first.id == hashlib.sha256(a1.encode()).hexdigest()[:12]
    shown = repr(listed)
    for token in (a1, a2, b):
        assert token not in shown
        assert hashlib.sha256(token.encode()).hexdigest() not in shown


def test_revoked_token_is_refused_at_once_and_still_counts(store: JobStore) -> None:
    token, other = store.create_token("alice"), store.create_token("alice")
    assert store.authenticate(token).status is TokenStatus.LIVE
    revoked = store.revoke_token(store.token_id(token))
    assert revoked.status is TokenStatus.REVOKED
    assert revoked.revoked is not None
    assert store.user_for_token(token) is None  # the very next lookup
    seen = store.authenticate(token)
    assert (seen.status, seen.revoked, seen.user) == (TokenStatus.REVOKED, revoked.revoked, "alice")
    assert store.user_for_token(other) == "alice"  # the user's other tokens still work
    assert store.revoke_token(revoked.id).revoked == revoked.revoked  # again: no change
    with pytest.raises(NotFound, match="icgd token list"):
        store.revoke_token("000000000000")
    store.revoke_token(store.token_id(other))
    # every token revoked: the count stays, so a server that had tokens stays closed
    assert store.count_tokens() == 2
    assert {t.status for t in store.list_tokens()} == {TokenStatus.REVOKED}


def test_expired_token_is_refused_and_still_counts(store: JobStore) -> None:
    token = store.create_token("alice", expires_in_s=5.0)  # long enough for a loaded machine
    forever = store.create_token("bob")
    info = store.authenticate(token)
    assert info.status is TokenStatus.LIVE
    assert timedelta(seconds=4.9) < info.expires - info.created <= timedelta(seconds=5.0)
    assert store.user_for_token(token) == "alice"
    deadline = time.monotonic() + 60  # a hang guard: wait for the expiry, not a set time
    while store.user_for_token(token) is not None:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    expired = store.authenticate(token)
    assert (expired.status, expired.user) == (TokenStatus.EXPIRED, "alice")
    assert expired.last_used == info.last_used  # a refused token records no use
    assert store.user_for_token(forever) == "bob"
    assert store.count_tokens() == 2
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="expires_in_s"):
            store.create_token("alice", expires_in_s=bad)


def test_last_use_is_written_at_most_once_per_interval(store: JobStore, store_url, raw_sql):
    token = store.create_token("alice")
    token_id = store.token_id(token)

    def stored_last_used():
        return raw_sql(store_url, "SELECT last_used FROM tokens WHERE id = ?", (token_id,))[0][0]

    assert stored_last_used() is None
    first = store.authenticate(token)
    assert first.last_used is not None
    assert abs(first.last_used - datetime.now(UTC)) < timedelta(seconds=5)
    written = stored_last_used()
    time.sleep(0.05)
    again = store.authenticate(token)  # within the minute: nothing is written
    assert again.last_used == first.last_used
    assert stored_last_used() == written
    later = store.authenticate(token, touch_every_s=0.01)  # past the interval: written again
    assert later.last_used > first.last_used
    assert stored_last_used() != written
    assert store.list_tokens()[0].last_used == later.last_used
    store.user_for_token(token)  # a plain lookup records nothing
    assert store.list_tokens()[0].last_used == later.last_used
    store.revoke_token(token_id)
    assert store.authenticate(token, touch_every_s=0).last_used == later.last_used
    assert store.authenticate("icgd_unknown") is None
    assert store.authenticate("") is None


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
