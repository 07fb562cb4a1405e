"""The job life cycle as a table: every forbidden status change is refused, on SQLite and on a
real PostgreSQL server, and a lost lease is settled the same way by the sweep and `requeue`."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import pytest

from worker.store import (
    JOB_TRANSITIONS,
    Actor,
    ErrorKind,
    ForbiddenTransition,
    Job,
    JobStatus,
    JobStore,
)
from worker.store._transitions import check_transition

CONFIG = {"schedule": {"A": 2, "B": 4, "C": 6, "final": 2}, "mode": "icgd"}
FILES = [{"name": "scan.npy", "size": 1024, "sha256": "0" * 64}]
TRIPLES = list(itertools.product(JobStatus, JobStatus, Actor))
FORBIDDEN = [t for t in TRIPLES if t[2] not in JOB_TRANSITIONS.get(t[:2], frozenset())]


def _queued(store: JobStore, max_attempts: int = 3) -> Job:
    dataset = store.create_dataset("alice", "scan", FILES)
    return store.create_job("alice", dataset.id, CONFIG, max_attempts=max_attempts)


def _running(store: JobStore, max_attempts: int = 3) -> Job:
    job = _queued(store, max_attempts)
    claimed = store.claim("w1", 300)
    assert claimed is not None
    assert claimed.id == job.id  # nothing else is left queued by these tests
    return claimed


def _in(store: JobStore, status: JobStatus) -> Job:
    """A new job in `status`, reached through the store's own operations."""
    if status is JobStatus.QUEUED:
        return _queued(store)
    if status is JobStatus.RUNNING:
        return _running(store)
    if status is JobStatus.SUCCEEDED:
        return store.finish(_running(store).id, "w1", "/results/x")
    if status is JobStatus.FAILED:
        return store.fail(_running(store).id, "w1", ErrorKind.USER_ERROR, "bad input")
    if status is JobStatus.CANCELLED:
        return store.request_cancel(_queued(store).id)
    raise AssertionError(status)


def _settle(store: JobStore, job: Job) -> None:
    """Leave no job queued or running behind (the next `_running` claims the oldest)."""
    now = store.get_job(job.id)
    if now.status is JobStatus.QUEUED:
        store.request_cancel(job.id)
    elif now.status is JobStatus.RUNNING:
        store.fail(job.id, now.worker_id, ErrorKind.SYSTEM_ERROR, "test over")


def test_the_table_lets_nothing_leave_a_finished_job_and_every_status_be_reached() -> None:
    assert not any(current.terminal for current, _ in JOB_TRANSITIONS)
    assert {target for _, target in JOB_TRANSITIONS} == set(JobStatus)
    assert all(actors for actors in JOB_TRANSITIONS.values())
    assert 0 < len(FORBIDDEN) < len(TRIPLES)


@pytest.mark.parametrize(("current", "target", "actor"), TRIPLES)
def test_check_transition_follows_the_table(current, target, actor) -> None:
    if (current, target, actor) in FORBIDDEN:
        with pytest.raises(ForbiddenTransition, match="cannot act on job j1") as caught:
            check_transition("j1", current, target, actor, "act on")
        assert (caught.value.current, caught.value.target, caught.value.actor) == (
            current,
            target,
            actor,
        )
    else:
        check_transition("j1", current, target, actor, "act on")


def _move(store: JobStore, job_id: str, target: JobStatus, actor: Actor) -> None:
    with store._tx(write=True) as tx:
        row = store._locked_job(tx, job_id)
        store._move(tx, row, target, actor, "move", {"worker_id": "intruder"})


def test_every_forbidden_transition_is_refused_and_changes_nothing(store: JobStore) -> None:
    """Through the one function every status change takes, inside a real transaction."""
    for current, target, actor in FORBIDDEN:
        job = _in(store, current)
        before = store.get_job(job.id)
        with pytest.raises(ForbiddenTransition) as caught:
            _move(store, job.id, target, actor)
        assert (caught.value.current, caught.value.target, caught.value.actor) == (
            current,
            target,
            actor,
        )
        assert store.get_job(job.id) == before, (current, target, actor)
        _settle(store, job)


_OPERATIONS: dict[str, tuple[Actor, JobStatus, Callable[[JobStore, str], Job]]] = {
    "finish": (Actor.WORKER, JobStatus.SUCCEEDED, lambda s, j: s.finish(j, "w1", "/r")),
    "fail": (Actor.WORKER, JobStatus.FAILED, lambda s, j: s.fail(j, "w1", "user_error", "x")),
    "mark_cancelled": (Actor.WORKER, JobStatus.CANCELLED, lambda s, j: s.mark_cancelled(j, "w1")),
    "release": (Actor.WORKER, JobStatus.QUEUED, lambda s, j: s.release(j, "w1")),
    "requeue": (Actor.SUPERVISOR, JobStatus.QUEUED, lambda s, j: s.requeue(j, "w1", "died")),
    "request_cancel": (Actor.SUBMITTER, JobStatus.CANCELLED, lambda s, j: s.request_cancel(j)),
}


@pytest.mark.parametrize("operation", sorted(_OPERATIONS))
def test_each_operation_is_refused_where_the_table_forbids_it(store, operation) -> None:
    """Every public status change, asked of a job in each status it may not leave that way."""
    actor, target, call = _OPERATIONS[operation]
    refused = 0
    for current in JobStatus:
        if current is JobStatus.RUNNING:
            continue  # the holder's own moves: the contract suite
        if operation == "request_cancel" and current is JobStatus.CANCELLED:
            continue  # asking again changes nothing (the contract suite)
        job = _in(store, current)
        before = store.get_job(job.id)
        if actor in JOB_TRANSITIONS.get((current, target), frozenset()):
            assert call(store, job.id).status is target
        else:
            with pytest.raises(ForbiddenTransition, match=f"cannot .* job {job.id}"):
                call(store, job.id)
            assert store.get_job(job.id) == before
            refused += 1
        _settle(store, job)
    assert refused >= 2


def _expire(raw_sql, url: str, job_id: str) -> None:
    """End the job's lease now (its creation time is in the past)."""
    raw_sql(url, "UPDATE jobs SET lease_expires = created WHERE id = ?", (job_id,))


@pytest.mark.parametrize("situation", ["retry", "last attempt", "cancel asked"])
def test_the_sweep_and_requeue_settle_a_lost_lease_alike(store, store_url, raw_sql, situation):
    outcomes = []
    for settle in ("sweep", "requeue"):
        job = _running(store, max_attempts=1 if situation == "last attempt" else 3)
        if situation == "cancel asked":
            store.request_cancel(job.id)
        if settle == "sweep":
            _expire(raw_sql, store_url, job.id)
            assert store.reclaim_expired() == [job.id]
        else:
            store.requeue(job.id, "w1", "its process died")
        after = store.get_job(job.id)
        outcomes.append((after.status, after.error.kind if after.error else None))
        assert after.lease_expires is None
        _settle(store, job)
    expected = {
        "retry": (JobStatus.QUEUED, None),
        "last attempt": (JobStatus.FAILED, ErrorKind.WORKER_LOST),
        "cancel asked": (JobStatus.CANCELLED, None),
    }[situation]
    assert outcomes == [expected, expected]
