"""kill -9 at seeded pseudo-random points: no job loses data.

A real supervisor (a process of its own) runs real job children on a temporary SQLite store.
One job runs uninterrupted first: its results are the reference.  Then each job of a seeded
plan is killed at chosen points, the point being a progress iteration observed in the store
(or "as soon as its process exists", during start-up):

- `child`: kill -9 of the job's process (what the OOM killer does): the supervisor requeues
  the job, the attempt counted;
- `host`: kill -9 of the child and of the supervisor (the host goes down): a new supervisor
  on the same store takes the job back once its (short) lease expired, the attempt counted;
- `supervisor`: kill -9 of the supervisor alone: the orphaned child notices, checkpoints and
  gives the job back (the attempt given back); a new supervisor resumes it.

Every job must end `succeeded` with results bit-identical to the reference, or `failed` as
`worker_lost` exactly when the kills used up its attempts.  Real time only bounds hangs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zarr
from _jobkit import FAST, add_ready_dataset, job_children, supervisor_process, wait_for

from worker.store import ErrorKind, Job, JobStatus, JobStore, open_store

pytestmark = pytest.mark.slow

SEED = 20240611
TOTAL = 150  # iterations per job: about 2 s of work on this dataset
MAX_ATTEMPTS = 3
N_JOBS = 5
MIN_KILLS = 11
LAST_TARGET = 80  # kill points: iterations before this one (70 to spare), or -1 (start-up)
SETTINGS = dataclasses.replace(FAST, lease_s=3.0)  # a host kill costs one lease: keep it short
HANG_GUARD_S = 180.0

_MODES = ("child", "child", "host", "supervisor")
_TERMINAL = (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED)
_COUNTED = ("child", "host")  # kills that use up an attempt


@dataclasses.dataclass(frozen=True)
class Kill:
    mode: str  # child | host | supervisor
    target: int  # kill once this iteration is stored; -1: as soon as the child exists


def kill_plan(seed: int) -> list[list[Kill]]:
    """The kills of each job, from `seed` alone.

    Plans are drawn from the seeded generator until one has at least `MIN_KILLS` kills, two of
    each mode, a start-up kill, and a job whose kills use up all its attempts.
    """
    rng = np.random.default_rng(seed)
    while True:
        plan = [
            [
                Kill(
                    str(rng.choice(_MODES)),
                    -1 if rng.random() < 0.15 else int(rng.integers(0, LAST_TARGET)),
                )
                for _ in range(int(rng.integers(1, MAX_ATTEMPTS + 1)))
            ]
            for _ in range(N_JOBS)
        ]
        kills = [k for job in plan for k in job]
        if (
            len(kills) >= MIN_KILLS
            and all(sum(k.mode == mode for k in kills) >= 2 for mode in _MODES)
            and any(k.target == -1 for k in kills)
            and any(sum(k.mode in _COUNTED for k in job) >= MAX_ATTEMPTS for job in plan)
        ):
            return plan


def _arrays(path: str) -> dict[str, np.ndarray]:
    group = zarr.open_group(path, mode="r")
    return {
        name: member[...]
        for name, member in group.members(max_depth=None)
        if isinstance(member, zarr.Array)
    }


class _Cluster:
    """One supervisor process at a time on one store and one storage folder."""

    def __init__(self, url: str, storage: Path) -> None:
        self.url, self.storage = url, storage
        self.process: subprocess.Popen[bytes] | None = None
        self.started = 0

    def start(self) -> None:
        assert self.process is None
        self.process = supervisor_process(self.url, self.storage, SETTINGS)
        self.started += 1

    def kill(self) -> None:
        assert self.process is not None
        self.process.kill()
        self.process.wait()
        self.process = None

    def stop(self) -> None:
        if self.process is None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=HANG_GUARD_S)
        finally:
            if self.process.poll() is None:
                self.process.kill()
                self.process.wait()
            self.process = None

    def child(self) -> int | None:
        """The pid of the job process of this (one-slot) supervisor, if one is running."""
        assert self.process is not None
        children = job_children(self.process.pid)
        assert len(children) <= 1, children
        return children[0] if children else None

    def log(self) -> str:
        path = self.storage.parent / "supervisor.log"
        return path.read_text(errors="replace")[-4000:] if path.exists() else ""


def _poll(what: str, predicate: Callable[[], Any], cluster: _Cluster) -> Any:
    try:
        return wait_for(what, predicate, HANG_GUARD_S)
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n--- supervisor log ---\n{cluster.log()}") from None


def _target_reached(store: JobStore, job_id: str, kill: Kill, stale: dict, old: set[str], cluster):
    """The job, once its current attempt (a claim not in `old`, progress not `stale`) reached
    `kill.target`, with the child's pid; or the job alone once it ended."""
    job = store.get_job(job_id)
    if job.status in _TERMINAL:
        return job, None
    if job.status != JobStatus.RUNNING or job.worker_id in old:
        return None
    pid = cluster.child()
    if pid is None:
        return None
    if kill.target >= 0:
        progress = job.progress
        iterating = ": iteration " in (progress.get("message") or "")
        if progress == stale or not iterating or (progress.get("iteration") or 0) < kill.target:
            return None
    return job, pid


def _moved_on(job: Job, worker: str) -> Job | None:
    """The job once the attempt of `worker` no longer holds it (requeued, released, ended)."""
    return job if job.worker_id != worker or job.status in _TERMINAL else None


def _strike(store: JobStore, job_id: str, kill: Kill, pid: int, worker: str, cluster) -> bool:
    """Deliver `kill` to the attempt of `worker` (child `pid`); whether it interrupted it."""
    if kill.mode == "child":
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        job = _poll(
            "the supervisor to settle the killed attempt",
            lambda: _moved_on(store.get_job(job_id), worker),
            cluster,
        )
    elif kill.mode == "host":
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        cluster.kill()
        job = store.get_job(job_id)  # nothing can change it until a new supervisor runs
        cluster.start()
    elif kill.mode == "supervisor":
        cluster.kill()
        job = _poll(
            "the orphaned child to give the job back",
            lambda: _moved_on(store.get_job(job_id), worker),
            cluster,
        )
        cluster.start()
    else:
        raise AssertionError(kill.mode)
    return job.status != JobStatus.SUCCEEDED  # else the attempt had already finished the job


def _run_job(store, cluster, dataset: str, config: dict, kills: list[Kill]) -> tuple[Job, list]:
    """Create a job, deliver `kills` to it, wait for its end; the job and the kills landed
    (the others came too late: the attempt had finished the job, or the job had ended)."""
    job = store.create_job("alice", dataset, config, max_attempts=MAX_ATTEMPTS)
    stale: dict = dict(job.progress)
    old: set[str] = set()
    landed: list[Kill] = []
    for kill in kills:
        found, pid = _poll(
            f"job {job.id} to reach {kill}",
            lambda k=kill, s=stale, o=frozenset(old): _target_reached(
                store, job.id, k, s, o, cluster
            ),
            cluster,
        )
        if found.status in _TERMINAL:
            break
        if _strike(store, job.id, kill, pid, found.worker_id, cluster):
            landed.append(kill)
        old.add(found.worker_id)
        after = store.get_job(job.id)
        stale = dict(after.progress)
        if after.status in _TERMINAL:
            break
    done = _poll(
        f"job {job.id} to end",
        lambda: (j := store.get_job(job.id)).status in _TERMINAL and j,
        cluster,
    )
    return done, landed


def test_kill_minus_9_at_random_points_loses_no_data(fault_data, tmp_path, capsys):
    plan = kill_plan(SEED)

    store = open_store(f"sqlite://{tmp_path / 'jobs.db'}")
    cluster = _Cluster(f"sqlite://{store.path}", tmp_path / "storage")
    dataset = add_ready_dataset(store, fault_data.path)
    config = fault_data.config(TOTAL)
    started = time.monotonic()  # for the printed summary only
    outcomes = []
    try:
        cluster.start()
        reference, landed = _run_job(store, cluster, dataset, config, [])
        assert reference.status is JobStatus.SUCCEEDED, (reference.error, cluster.log())
        assert reference.attempt == 1
        expected = _arrays(reference.result_path)
        assert {"object", "probe", "positions/final", "metrics/error"} <= set(expected)
        for kills in plan:
            outcomes.append((kills, *_run_job(store, cluster, dataset, config, kills)))
    finally:
        cluster.stop()
        store.close()

    survived = identical = failed = 0
    for kills, job, landed in outcomes:
        counted = sum(k.mode in _COUNTED for k in landed)
        context = (job.id, kills, landed, job.status, job.attempt, job.error)
        for text in (job.error.detail if job.error else "", job.progress.get("message") or ""):
            assert str(tmp_path) not in text, context  # no server path reaches the user
        if counted >= MAX_ATTEMPTS:
            assert job.status is JobStatus.FAILED, context
            assert job.error.kind is ErrorKind.WORKER_LOST, context
            assert job.attempt == MAX_ATTEMPTS, context
            failed += 1
        else:
            assert job.status is JobStatus.SUCCEEDED, context
            assert job.attempt == counted + 1, context  # a supervisor kill costs no attempt
            got = _arrays(job.result_path)
            assert got.keys() == expected.keys(), context
            for name, array in expected.items():
                assert got[name].dtype == array.dtype, (name, context)
                assert np.array_equal(got[name], array, equal_nan=True), (name, context)
            assert zarr.open_group(job.result_path, mode="r").attrs["completed"] is True
            assert not (Path(job.result_path).parent / "checkpoint").exists(), context
            identical += 1
        survived += len(landed)

    assert survived >= 10, outcomes  # the kills really interrupted running jobs
    assert failed >= 1
    assert identical >= 1
    by_mode = {m: sum(k.mode == m for _, _, ks in outcomes for k in ks) for m in _COUNTED}
    by_mode["supervisor"] = survived - sum(by_mode.values())
    missed = [(k.mode, k.target) for kills, _, landed in outcomes for k in kills[len(landed) :]]
    with capsys.disabled():
        print(
            f"\nkill -9 faults (seed {SEED}): {survived} kills survived"
            f" ({by_mode['child']} job process, {by_mode['host']} job process + supervisor,"
            f" {by_mode['supervisor']} supervisor only), {identical} jobs bit-identical to the"
            f" uninterrupted run, {failed} failed as worker_lost at the attempt limit,"
            f" data lost: none ({cluster.started} supervisors,"
            f" {time.monotonic() - started:.0f} s); too late to interrupt: {missed or 'none'}"
        )
