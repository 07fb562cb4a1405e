"""The job-store contract of the worker's value scan (`verifying` datasets), on SQLite and on a
real PostgreSQL server: the claim, its lease, the outcome, and the jobs waiting for it."""

from __future__ import annotations

import threading

import pytest

from worker.store import (
    DatasetStatus,
    ErrorKind,
    IllegalTransition,
    JobStatus,
    JobStore,
    NotFound,
    open_store,
)

CONFIG = {"schedule": {"A": 2, "B": 4, "C": 6, "final": 2}, "mode": "icgd"}
FILES = [{"name": "scan.npy", "size": 1024, "sha256": "0" * 64, "role": "data"}]
PROBED = {"format": "npy", "n_frames": 16, "data": {"format": "auto"}}


def _verifying(store: JobStore, owner: str = "alice") -> str:
    """A dataset as the service leaves it after the light probe."""
    dataset = store.create_dataset(owner, "scan", FILES)
    return store.update_dataset(dataset.id, DatasetStatus.VERIFYING, info=PROBED).id


def _ready(store: JobStore, owner: str = "alice") -> str:
    dataset = store.create_dataset(owner, "scan", FILES)
    return store.update_dataset(dataset.id, DatasetStatus.READY, info=PROBED).id


def _expire_claim(raw_sql, url: str, dataset_id: str) -> None:
    """End the verifier's lease now (the dataset's creation time is in the past)."""
    raw_sql(url, "UPDATE datasets SET verify_lease_expires = created WHERE id = ?", (dataset_id,))


def test_the_claim_takes_the_oldest_verifying_dataset_once(store: JobStore) -> None:
    _ready(store)
    store.create_dataset("alice", "still uploading", FILES)
    first, second = _verifying(store), _verifying(store)
    a = store.claim_verification("v1", 30)
    assert (a.id, a.status, a.verifier_id, a.verify_attempt) == (first, "verifying", "v1", 1)
    assert a.verify_lease_expires is not None
    assert a.verify_lease_expires > a.created
    assert a.info == PROBED
    b = store.claim_verification("v2", 30)
    assert (b.id, b.verifier_id) == (second, "v2")
    assert store.claim_verification("v3", 30) is None  # held ones are not taken again
    assert store.get_dataset(first).verifier_id == "v1"


def test_two_claimers_racing_never_verify_the_same_dataset(store: JobStore, store_url) -> None:
    ids = {_verifying(store) for _ in range(12)}
    claimed: dict[str, list[str]] = {"v1": [], "v2": []}
    barrier = threading.Barrier(2)

    def claimer(name: str) -> None:
        with open_store(store_url) as own:  # its own connections, as another worker has
            barrier.wait(30)
            while (dataset := own.claim_verification(name, 30)) is not None:
                claimed[name].append(dataset.id)
                own.finish_verification(dataset.id, name, info={"values_checked": True})

    threads = [threading.Thread(target=claimer, args=(name,)) for name in claimed]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    everything = claimed["v1"] + claimed["v2"]
    assert sorted(everything) == sorted(ids)  # each exactly once: no duplicate, none missed
    assert {store.get_dataset(i).status for i in ids} == {DatasetStatus.READY}


def test_renewing_is_for_the_holder_only(store: JobStore) -> None:
    dataset_id = _verifying(store)
    claimed = store.claim_verification("v1", 30)
    assert store.renew_verification(dataset_id, "v1", 300) is True
    renewed = store.get_dataset(dataset_id)
    assert renewed.verify_lease_expires > claimed.verify_lease_expires
    assert store.renew_verification(dataset_id, "intruder", 300) is False
    assert store.get_dataset(dataset_id) == renewed
    store.finish_verification(dataset_id, "v1", info={"values_checked": True})
    assert store.renew_verification(dataset_id, "v1", 300) is False  # nothing left to hold


def test_ready_merges_the_scan_info_into_the_probe_info(store: JobStore) -> None:
    dataset_id = _verifying(store)
    store.claim_verification("v1", 30)
    done = store.finish_verification(
        dataset_id, "v1", info={"n_frames": 16, "values_checked": True}
    )
    assert done.status is DatasetStatus.READY
    assert done.info == {**PROBED, "values_checked": True}
    assert (done.reason, done.verifier_id, done.verify_lease_expires) == (None, None, None)
    assert store.get_dataset(dataset_id) == done


def test_only_the_holder_records_the_outcome(store: JobStore) -> None:
    dataset_id = _verifying(store)
    store.claim_verification("v1", 30)
    with pytest.raises(IllegalTransition, match="held by 'v1', not 'v2'"):
        store.finish_verification(dataset_id, "v2", reason="frame 3 holds NaN")
    with pytest.raises(IllegalTransition):
        store.release_verification(dataset_id, "v2")
    with pytest.raises(ValueError, match="either the scan's info or a reason"):
        store.finish_verification(dataset_id, "v1")
    with pytest.raises(ValueError, match="either the scan's info or a reason"):
        store.finish_verification(dataset_id, "v1", info={}, reason="both")
    with pytest.raises(NotFound):
        store.finish_verification("no-such-dataset", "v1", reason="x")
    assert store.get_dataset(dataset_id).status is DatasetStatus.VERIFYING
    store.finish_verification(dataset_id, "v1", reason="frame 3 holds NaN")
    with pytest.raises(IllegalTransition, match="it is invalid"):  # recorded once
        store.finish_verification(dataset_id, "v1", info={"values_checked": True})


def test_jobs_wait_for_a_verifying_dataset_and_run_once_it_is_ready(store: JobStore) -> None:
    waiting = store.create_job("alice", _verifying(store), CONFIG)
    other = store.create_job("alice", _ready(store), CONFIG)
    claimed = store.claim("w1", 30)
    assert claimed.id == other.id  # the older job waits, the ready one goes first
    assert store.claim("w2", 30) is None
    store.claim_verification("v1", 30)
    store.finish_verification(waiting.dataset_id, "v1", info={"values_checked": True})
    later = store.claim("w2", 30)
    assert (later.id, later.status, later.attempt) == (waiting.id, JobStatus.RUNNING, 1)


def test_an_invalid_outcome_fails_the_waiting_jobs_with_the_reason(store: JobStore) -> None:
    dataset_id = _verifying(store)
    jobs = [store.create_job("alice", dataset_id, CONFIG) for _ in range(2)]
    cancelled = store.request_cancel(store.create_job("alice", dataset_id, CONFIG).id)
    unrelated = store.create_job("alice", _ready(store), CONFIG)
    store.claim_verification("v1", 30)
    reason = "scan.npy: file frame 5 holds NaN; fix the acquisition and upload again"
    done = store.finish_verification(dataset_id, "v1", reason=reason)
    assert (done.status, done.reason, done.verifier_id, done.info) == (
        "invalid",
        reason,
        None,
        None,
    )
    for job in jobs:
        failed = store.get_job(job.id)
        assert failed.status is JobStatus.FAILED
        assert failed.error.kind is ErrorKind.USER_ERROR
        assert f"dataset {dataset_id}" in failed.error.detail
        assert reason in failed.error.detail
        assert failed.finished is not None
        assert failed.attempt == 0
    assert store.get_job(cancelled.id) == cancelled
    assert store.get_job(unrelated.id).status is JobStatus.QUEUED
    assert store.claim("w1", 30).id == unrelated.id


def test_no_job_can_be_queued_on_an_invalid_dataset(store: JobStore) -> None:
    dataset_id = _verifying(store)
    store.create_job("alice", dataset_id, CONFIG)  # verifying: allowed, it waits
    store.update_dataset(dataset_id, DatasetStatus.INVALID, reason="frame 2 is empty")
    assert store.list_jobs(status="failed")[0].error.detail.endswith("frame 2 is empty")
    with pytest.raises(IllegalTransition, match=r"is invalid \(frame 2 is empty\)"):
        store.create_job("alice", dataset_id, CONFIG)
    assert store.count_jobs() == 1


def test_a_lapsed_claim_is_reclaimed_then_given_up(store, store_url, raw_sql) -> None:
    dataset_id = _verifying(store)
    job = store.create_job("alice", dataset_id, CONFIG)
    assert store.claim_verification("v1", 30, max_attempts=2).verify_attempt == 1
    assert store.claim_verification("v2", 30, max_attempts=2) is None  # still held
    _expire_claim(raw_sql, store_url, dataset_id)  # v1 died: its lease lapses
    again = store.claim_verification("v2", 30, max_attempts=2)
    assert (again.id, again.verifier_id, again.verify_attempt) == (dataset_id, "v2", 2)
    assert store.renew_verification(dataset_id, "v1", 30) is False  # v1 lost it
    with pytest.raises(IllegalTransition):
        store.finish_verification(dataset_id, "v1", info={"values_checked": True})
    _expire_claim(raw_sql, store_url, dataset_id)  # v2 died too, on the last attempt
    assert store.claim_verification("v3", 30, max_attempts=2) is None
    given_up = store.get_dataset(dataset_id)
    assert given_up.status is DatasetStatus.INVALID
    assert "interrupted 2 times" in given_up.reason
    failed = store.get_job(job.id)
    assert (failed.status, failed.error.kind) == (JobStatus.FAILED, ErrorKind.USER_ERROR)
    assert "interrupted 2 times" in failed.error.detail


def test_a_release_gives_the_attempt_back(store: JobStore) -> None:
    dataset_id = _verifying(store)
    store.claim_verification("v1", 30)
    back = store.release_verification(dataset_id, "v1")
    assert (back.status, back.verifier_id, back.verify_attempt) == ("verifying", None, 0)
    again = store.claim_verification("v2", 30)
    assert (again.id, again.verify_attempt) == (dataset_id, 1)


def test_verifying_again_resets_the_claims(store: JobStore) -> None:
    dataset_id = _verifying(store)
    store.claim_verification("v1", 30)
    fresh = store.update_dataset(dataset_id, DatasetStatus.VERIFYING, info=PROBED)
    assert (fresh.verifier_id, fresh.verify_lease_expires, fresh.verify_attempt) == (None, None, 0)
    assert store.claim_verification("v2", 30).verifier_id == "v2"
