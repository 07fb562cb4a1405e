"""The job-store contract for datasets, uploads and API tokens, checked on SQLite and on a real
PostgreSQL server (jobs: test_store_contract.py)."""

from __future__ import annotations

import hashlib
import threading
import time
from datetime import UTC, datetime, timedelta

import pytest

from worker.store import (
    DatasetStatus,
    IllegalTransition,
    JobStore,
    NotFound,
    TokenStatus,
)

CONFIG = {"schedule": {"A": 2, "B": 4, "C": 6, "final": 2}, "mode": "icgd", "seed": 7}
FILES = [{"name": "scan.npy", "size": 1024, "sha256": "0" * 64}]


def _dataset(store: JobStore, owner: str = "alice") -> str:
    return store.create_dataset(owner, "scan", FILES, {"microscope": "ARM"}).id


def _job(store: JobStore, owner: str = "alice", **kw):
    return store.create_job(owner, _dataset(store, owner), CONFIG, {"sample": "MoS2"}, **kw)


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
