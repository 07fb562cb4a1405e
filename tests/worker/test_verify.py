"""The worker's verify step: a real Verifier scans the values of `verifying` datasets in its
bounded child, on SQLite and on PostgreSQL; stopped, it gives the dataset back; killed, its
claim lapses and the next verifier takes the dataset again."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from worker.store import DatasetStatus, ErrorKind, JobStatus, JobStore
from worker.verify import Verifier, VerifySettings

CONFIG = {"mode": "icgd"}
_CLAIM_DEADLINE_S = 60.0  # generous: only bounds a wait that normally takes a fraction of it


def _cube(path: Path, nan_frame: int | None = None) -> Path:
    """A (4, 4, 16, 16) float32 datacube as .npy, with NaN in one frame when asked."""
    cube = np.random.default_rng(0).uniform(0.1, 1.0, (4, 4, 16, 16)).astype(np.float32)
    if nan_frame is not None:
        cube.reshape(16, 16, 16)[nan_frame, 3, 7] = np.nan
    np.save(path, cube)
    return path


def _verifying(store: JobStore, path: Path) -> str:
    """A dataset of ``path`` as the service leaves it after the light probe."""
    files = [{"name": "scan.npy", "size": 1, "sha256": None, "path": str(path), "role": "data"}]
    dataset = store.create_dataset("alice", "scan", files)
    info = {"format": "npy", "data": {"format": "npy"}}
    return store.update_dataset(dataset.id, DatasetStatus.VERIFYING, info=info).id


def _wait_claimed(store: JobStore, dataset_id: str) -> None:
    deadline = time.monotonic() + _CLAIM_DEADLINE_S
    while store.get_dataset(dataset_id).verifier_id is None:
        assert time.monotonic() < deadline, "the verifier never claimed the dataset"
        time.sleep(0.05)


def test_a_clean_dataset_turns_ready_and_its_waiting_job_may_run(store, tmp_path) -> None:
    dataset_id = _verifying(store, _cube(tmp_path / "scan.npy"))
    job = store.create_job("alice", dataset_id, CONFIG)
    assert store.claim("w1", 30) is None  # the job waits for the scan
    done = Verifier(store, "host").verify_next()
    assert done.id == dataset_id
    assert done.status is DatasetStatus.READY
    assert done.info["values_checked"] is True
    assert done.info["format"] == "npy"
    assert done.info["scan_shape"] == [4, 4]
    assert done.info["data"] == {"format": "npy"}  # what the light probe recorded stays
    assert Verifier(store, "host").verify_next() is None  # nothing else waits
    assert store.claim("w1", 30).id == job.id


def test_a_nan_frame_makes_it_invalid_naming_the_frame_and_fails_its_jobs(store, tmp_path):
    path = _cube(tmp_path / "scan.npy", nan_frame=9)
    dataset_id = _verifying(store, path)
    job = store.create_job("alice", dataset_id, CONFIG)
    done = Verifier(store, "host").verify_next()
    assert done.status is DatasetStatus.INVALID
    assert "frame 9" in done.reason
    assert "NaN" in done.reason
    assert str(path) not in done.reason  # the user's name of the file, not the server path
    assert "scan.npy" in done.reason
    failed = store.get_job(job.id)
    assert failed.status is JobStatus.FAILED
    assert failed.error.kind is ErrorKind.USER_ERROR
    assert done.reason in failed.error.detail


def test_the_limits_bound_the_scan_and_the_reason_says_so(store, tmp_path) -> None:
    fifo = tmp_path / "stuck.npy"
    os.mkfifo(fifo)  # opening it for reading blocks until a writer comes: none will
    dataset_id = _verifying(store, fifo)
    settings = VerifySettings(cpu_s=30, wall_s=1.5)
    done = Verifier(store, "host", settings).verify_next()
    assert done.status is DatasetStatus.INVALID
    assert done.reason.startswith("scan.npy: reading the file took more than 1.5 s")
    assert store.get_dataset(dataset_id) == done


def test_a_stopped_verifier_gives_the_dataset_back(store, tmp_path) -> None:
    fifo = tmp_path / "stuck.npy"
    os.mkfifo(fifo)
    dataset_id = _verifying(store, fifo)
    stop = threading.Event()
    verifier = Verifier(store, "host", VerifySettings(lease_s=3, poll_s=0.05))
    thread = threading.Thread(target=verifier.run, args=(stop,))
    thread.start()
    _wait_claimed(store, dataset_id)
    stop.set()
    thread.join(60)
    assert not thread.is_alive()
    back = store.get_dataset(dataset_id)
    assert (back.status, back.verifier_id, back.verify_attempt) == ("verifying", None, 0)


_VERIFIER = textwrap.dedent(
    """
    import sys
    from worker.store import open_store
    from worker.verify import Verifier, VerifySettings
    store = open_store(sys.argv[1])
    Verifier(store, "doomed", VerifySettings(lease_s=600)).verify_next()
    """
)


def test_a_verifier_killed_mid_scan_is_reclaimed(store, store_url, raw_sql, tmp_path) -> None:
    data = tmp_path / "scan.npy"
    os.mkfifo(data)  # the scan blocks on it: it is surely still running when killed
    dataset_id = _verifying(store, data)
    job = store.create_job("alice", dataset_id, CONFIG)
    doomed = subprocess.Popen(
        [sys.executable, "-c", _VERIFIER, store_url],
        start_new_session=True,  # its own group: the kill takes its scan child along
    )
    try:
        _wait_claimed(store, dataset_id)
    finally:
        os.killpg(doomed.pid, signal.SIGKILL)  # the host of that worker is gone
        doomed.wait(30)
    held = store.get_dataset(dataset_id)
    assert (held.status, held.verify_attempt) == ("verifying", 1)
    assert held.verifier_id.startswith("doomed/")
    assert Verifier(store, "next").verify_next() is None  # its lease has not lapsed yet
    raw_sql(
        store_url, "UPDATE datasets SET verify_lease_expires = created WHERE id = ?", (dataset_id,)
    )
    data.unlink()
    _cube(data)  # the file is readable now: the second scan can finish
    done = Verifier(store, "next").verify_next()
    assert (done.id, done.status, done.verify_attempt) == (dataset_id, "ready", 2)
    assert store.claim("w1", 30).id == job.id


@pytest.mark.parametrize("lease_s", [0.0, -1.0])
def test_bad_settings_are_refused(lease_s: float) -> None:
    with pytest.raises(ValueError, match="lease_s must be > 0"):
        VerifySettings(lease_s=lease_s)
