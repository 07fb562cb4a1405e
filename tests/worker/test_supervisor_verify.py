"""The supervisor's verify step: beside its job slots, a real supervisor scans the values of
`verifying` datasets; a job queued on one starts only once the scan has made it ready, and
fails with the reason when the scan makes it invalid."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from _jobkit import running_supervisor, wait_for

from worker.store import DatasetStatus, ErrorKind, JobStatus, JobStore


def _verifying(store: JobStore, path: Path) -> str:
    """A dataset of ``path`` as the service leaves it after the light probe."""
    files = [{"name": path.name, "size": path.stat().st_size, "sha256": None, "path": str(path)}]
    dataset = store.create_dataset("alice", path.stem, files)
    return store.update_dataset(dataset.id, DatasetStatus.VERIFYING, info={"format": "x"}).id


def _settled(store: JobStore, dataset_id: str):
    dataset = store.get_dataset(dataset_id)
    return dataset if dataset.status is not DatasetStatus.VERIFYING else None


def test_a_job_queued_while_verifying_runs_once_the_dataset_is_ready(
    store, store_url, tmp_path, tiny_data
) -> None:
    dataset_id = _verifying(store, tiny_data.path)
    job = store.create_job("alice", dataset_id, tiny_data.config(8))
    with running_supervisor(store_url, tmp_path / "storage"):
        ready = wait_for("the value scan", lambda: _settled(store, dataset_id))
        assert ready.status is DatasetStatus.READY, ready.reason
        assert ready.info["values_checked"] is True
        assert ready.info["format"] == "hdf5"  # the scan's info, merged over the probe's
        done = wait_for("the job", lambda: (j := store.get_job(job.id)).status.terminal and j)
    assert done.status is JobStatus.SUCCEEDED, done.error
    assert done.started >= ready.updated  # it started only after the dataset was ready


def test_an_invalid_scan_fails_the_waiting_job_and_the_supervisor_never_runs_it(
    store, store_url, tmp_path
) -> None:
    cube = np.ones((3, 3, 8, 8), np.float32)
    cube[1, 2, 4, 4] = np.inf
    path = tmp_path / "bad.npy"
    np.save(path, cube)
    dataset_id = _verifying(store, path)
    job = store.create_job("alice", dataset_id, {"mode": "icgd"})
    with running_supervisor(store_url, tmp_path / "storage") as supervisor:
        invalid = wait_for("the value scan", lambda: _settled(store, dataset_id))
        assert supervisor.running() == {}
    assert invalid.status is DatasetStatus.INVALID
    assert "file frame 5" in invalid.reason  # row 1, column 2 of a 3-wide scan
    failed = store.get_job(job.id)
    assert (failed.status, failed.error.kind, failed.attempt) == (
        JobStatus.FAILED,
        ErrorKind.USER_ERROR,
        0,
    )
    assert invalid.reason in failed.error.detail


def test_stopping_the_supervisor_gives_a_running_scan_back(store, store_url, tmp_path) -> None:
    fifo = tmp_path / "stuck.npy"
    os.mkfifo(fifo)  # the scan blocks on it until stopped
    dataset_id = _verifying(store, fifo)
    with running_supervisor(store_url, tmp_path / "storage"):
        wait_for("the claim", lambda: store.get_dataset(dataset_id).verifier_id)
    back = store.get_dataset(dataset_id)
    assert (back.status, back.verifier_id, back.verify_attempt) == ("verifying", None, 0)
