"""The supervisor runs real jobs in child processes: results, progress, cancel, kills, errors.

The cancel test runs on both store backends (PostgreSQL: a real throw-away server).  No test
here measures real time: what depends on intervals (grace periods, lease renewal, shutdown)
runs on a `ManualClock` the test moves, with a stub child in place of `worker.child`; real
time only bounds a hang.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import signal
import sys
import time
from datetime import datetime
from pathlib import Path

import pytest
import zarr
from _jobkit import FAST, ManualClock, add_ready_dataset, running_supervisor, wait_for
from PIL import Image

from icgd_core.results import RESULT_KEYS
from worker.store import ErrorKind, JobStatus, JobStore, open_store
from worker.supervisor import WorkerSettings, describe_exit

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
    seen: list[dict] = []  # each progress document stored, as far as polling catches them
    with running_supervisor(_url(db), tmp_path / "storage") as supervisor:
        while (now := db.get_job(job.id)).status in ("queued", "running"):
            if not seen or seen[-1] != now.progress:
                seen.append(now.progress)
            time.sleep(0.01)
        wait_for("the child to be reaped", lambda: supervisor.running() == {})
    done = db.get_job(job.id)
    assert done.status is JobStatus.SUCCEEDED, done.error
    assert done.attempt == 1

    # Progress moves forward only (how often it is stored is test_progress's, on a fake
    # clock: the counts here hold however fast or loaded the machine is).
    iterating = [p for p in seen if 0 < p["progress"] < 1 and ": iteration " in p["message"]]
    assert 1 <= len(iterating) <= 300
    iterations = [p["iteration"] for p in iterating]
    assert iterations == sorted(set(iterations))
    assert all(0 <= i < 300 for i in iterations)
    assert [p["progress"] for p in iterating] == sorted(p["progress"] for p in iterating)
    stage_index = [STAGES.index(p["stage"]) for p in iterating]
    assert stage_index == sorted(stage_index)
    assert all(p["eta_s"] is None or p["eta_s"] >= 0 for p in iterating)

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
    patient = dataclasses.replace(FAST, cancel_grace_s=3600.0)  # no SIGTERM during the test
    with running_supervisor(store_url, tmp_path / "storage", settings=patient):
        wait_for("20 iterations", lambda: _iteration(store, job.id) >= 20)
        store.request_cancel(job.id)
        done = wait_for("cancelled", lambda: _status(store, job.id, JobStatus.CANCELLED))
    # Cooperative: the child itself saw the request and saved its partial results (a child
    # stopped by a signal is released, and a released cancelled job has none).
    assert done.result_path is not None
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
        failed = wait_for("failed", lambda: _status(db, job.id, JobStatus.FAILED))
        wait_for("the child to be reaped", lambda: supervisor.running() == {})
    assert failed.attempt == 2
    assert failed.error.kind is ErrorKind.WORKER_LOST
    assert failed.error.detail.startswith("the job process was killed by SIGKILL (9)")
    assert "out-of-memory" in failed.error.detail
    assert "last allowed attempt (2 of 2)" in failed.error.detail
    assert "the worker's log of this attempt has the details" in failed.error.detail
    for text in (failed.error.detail, failed.progress.get("message") or ""):
        assert str(tmp_path) not in text  # server paths stay in the server's log
        assert "attempt-" not in text


def test_an_unresponsive_child_is_terminated_then_killed_on_cancel(db, tiny_data, tmp_path):
    settings = dataclasses.replace(FAST, lease_s=10.0, cancel_grace_s=0.3, kill_grace_s=0.5)
    job = db.create_job("alice", add_ready_dataset(db, tiny_data.path), tiny_data.config(LONG))
    with running_supervisor(_url(db), tmp_path / "storage", settings=settings) as sup:
        wait_for("5 iterations", lambda: _iteration(db, job.id) >= 5)
        pid = sup.running()[job.id]
        os.kill(pid, signal.SIGSTOP)  # hung: it can neither see the cancel nor handle SIGTERM
        try:
            db.request_cancel(job.id)
            done = wait_for("cancelled", lambda: _status(db, job.id, JobStatus.CANCELLED))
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


def test_describe_exit_names_signals_and_codes_but_no_path():
    assert describe_exit(-9).startswith("the job process was killed by SIGKILL (9)")
    assert "out-of-memory" in describe_exit(-9)
    assert "SIGSEGV" in describe_exit(-11)
    assert "signal 99 (99)" in describe_exit(-99)
    assert describe_exit(3) == (
        "the job process exited with code 3 without recording a result;"
        " the worker's log of this attempt has the details"
    )
    assert all("/" not in describe_exit(code) for code in (-9, -11, -99, 1, 3))


# -- timing on a manual clock -------------------------------------------------------------

# Fake seconds: the clock moves only when the test steps it, one poll per step.
SLOW = WorkerSettings(
    lease_s=60.0,  # fake seconds between renewals (lease / 3), real seconds in the store
    heartbeat_s=1.0,
    poll_s=1.0,
    reclaim_every_s=5.0,
    checkpoint_every=0,
    cancel_grace_s=30.0,
    kill_grace_s=10.0,
    shutdown_grace_s=25.0,
)

_STUBBORN_CHILD = """#!{python}
# Stands in for `python -m worker.child` (its arguments are ignored): it never touches the
# store and ignores SIGTERM, as a hung job would, so only SIGKILL ends it.
import os, signal, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
ready = os.path.join(os.path.dirname(sys.argv[0]), "ready-%d" % os.getpid())
open(ready, "w").close()  # SIGTERM is ignored from now on
while True:
    time.sleep(3600)
"""


@pytest.fixture
def stubborn_python(tmp_path: Path) -> str:
    """An 'interpreter' whose `-m worker.child` is a child that only SIGKILL ends."""
    stub = tmp_path / "stubborn-child"
    stub.write_text(_STUBBORN_CHILD.format(python=sys.executable))
    stub.chmod(0o755)
    return str(stub)


def _signals(caplog: pytest.LogCaptureFixture) -> list[str]:
    """The signals the supervisor logged sending, in order."""
    sent = []
    for record in caplog.records:
        for sig in ("SIGTERM", "SIGKILL"):
            if record.name == "icgd.worker" and f": {sig} to pid " in record.getMessage():
                sent.append(sig)
    return sent


@contextlib.contextmanager
def _stubborn_supervisor(db: JobStore, tmp_path: Path, stubborn_python: str, caplog):
    """A supervisor on a manual clock (SLOW settings) whose one job runs the stub child:
    `(clock, job, supervisor, child pid)` once the child ignores SIGTERM."""
    caplog.set_level(logging.INFO, logger="icgd.worker")
    clock = ManualClock()
    dataset = add_ready_dataset(db, tmp_path / "stubborn-child")  # never read by the stub
    job = db.create_job("alice", dataset, {})
    with running_supervisor(
        _url(db), tmp_path / "storage", settings=SLOW, clock=clock, python=stubborn_python
    ) as supervisor:
        clock.settle()  # the first turn (t = 0) claimed the job and started its child
        pid = supervisor.running()[job.id]
        wait_for("the stub child to start", (tmp_path / f"ready-{pid}").exists)
        yield clock, job, supervisor, pid


def test_cancel_escalates_to_sigterm_then_sigkill_after_the_grace_periods(
    db, tmp_path, stubborn_python, caplog
):
    with _stubborn_supervisor(db, tmp_path, stubborn_python, caplog) as (clock, job, _, _):
        assert db.get_job(job.id).status is JobStatus.RUNNING
        db.request_cancel(job.id)
        renewed_at, sent_at = [], {}
        expires = db.get_job(job.id).lease_expires
        while "SIGKILL" not in sent_at:
            assert clock.monotonic() < 100, sent_at  # a hang guard in fake seconds
            now = clock.step(SLOW.poll_s)
            seen = db.get_job(job.id)
            if seen.lease_expires != expires:  # only the supervisor renews: the stub cannot
                renewed_at.append(now)
                expires = seen.lease_expires
            for sig in _signals(caplog):
                sent_at.setdefault(sig, now)
        # The cancel was seen at t = 1: SIGTERM 30 s later, SIGKILL 10 s after that; the
        # lease was renewed every lease / 3 = 20 s meanwhile.
        assert sent_at == {"SIGTERM": 31.0, "SIGKILL": 41.0}
        assert renewed_at == [20.0, 40.0]
        done = wait_for(
            "the killed child to be reaped and its job settled",
            lambda: (clock.step(SLOW.poll_s), _status(db, job.id, JobStatus.CANCELLED))[1],
        )
    assert done.result_path is None  # the stub wrote nothing
    assert done.attempt == 1


def test_stop_gives_children_the_shutdown_grace_then_sigkill_and_releases_the_job(
    db, tmp_path, stubborn_python, caplog
):
    with _stubborn_supervisor(db, tmp_path, stubborn_python, caplog) as (
        clock, job, supervisor, pid
    ):
        waits = clock.waits
        supervisor.stop()
        clock.settle(waits + 1)  # the loop's wait returned (stop); the shutdown sleeps
        assert _signals(caplog) == ["SIGTERM"]
        while clock.monotonic() < SLOW.shutdown_grace_s - 1:
            clock.step(1.0)  # the child ignores SIGTERM: it checkpoints "forever"
            assert _signals(caplog) == ["SIGTERM"]
            assert _alive(pid)
        clock.advance(1.0)  # the grace is over: SIGKILL, and run() returns
    assert _signals(caplog) == ["SIGTERM", "SIGKILL"]
    released = db.get_job(job.id)
    assert (released.status, released.attempt, released.worker_id) == ("queued", 0, None)
