"""The job child before and while loading: the geometry and memory re-check, cancel honoured
between the loader's blocks, and which failures are the user's (issue #10, items 2–5).

The child's code runs in this process (`run_job`), against a real SQLite job store and the
tiny simulated dataset, so that the loader can be observed block by block."""

from __future__ import annotations

import logging
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from _jobkit import add_ready_dataset

import icgd_core.io.load
from icgd_core.io._source import FrameSource
from worker._protocol import ChildExit, ChildSpec
from worker.child import MEMORY_LIMIT_ENV, run_job
from worker.store import ErrorKind, Job, JobStatus


@pytest.fixture
def reads(monkeypatch) -> list[tuple[int, int]]:
    """Every block of frames any reader reads, as (start, stop)."""
    seen: list[tuple[int, int]] = []
    original = FrameSource.read_frames

    def counting(self, start: int, stop: int):
        seen.append((start, stop))
        return original(self, start, stop)

    monkeypatch.setattr(FrameSource, "read_frames", counting)
    return seen


def _run(sqlite_db, path: Path, config: dict, storage: Path, *, cancel: bool = False) -> Job:
    """A job on a ready dataset of `path`, run by the child in this process; the job after."""
    url, store = sqlite_db
    job = store.create_job("alice", add_ready_dataset(store, path), config)
    assert store.claim("w1", 60).id == job.id
    if cancel:
        store.request_cancel(job.id)
    spec = ChildSpec(url, str(storage), job.id, "w1", 60.0, 0.05, 0)
    assert run_job(spec) == ChildExit.SETTLED
    return store.get_job(job.id)


def _user_error(job: Job) -> str:
    """The detail of the failure of `job`, which must be the user's."""
    assert job.status is JobStatus.FAILED
    assert job.error.kind is ErrorKind.USER_ERROR, job.error.detail
    return job.error.detail


def _config(tiny_data, **experiment) -> dict:
    config = tiny_data.config(8)
    config["experiment"].update(experiment)
    return config


def test_a_cancel_is_honoured_while_the_dataset_loads(
    sqlite_db, tiny_data, tmp_path, monkeypatch, reads
):
    # one scan row (8 patterns of 32 x 32 float32) per block: the 8 x 8 scan takes 8 blocks
    monkeypatch.setattr(icgd_core.io.load, "_CHUNK_BYTES", 8 * 32 * 32 * 4, raising=True)
    job = _run(sqlite_db, tiny_data.path, _config(tiny_data), tmp_path / "s", cancel=True)
    assert job.status is JobStatus.CANCELLED
    assert job.result_path is None
    assert not (tmp_path / "s" / "jobs" / job.id / "results.zarr").exists()
    # honoured inside the loader's block loop: after its first block, before its last (a child
    # that refused before loading would read none)
    assert 1 <= len(reads) < 8


def test_without_a_cancel_the_loader_reads_every_block(
    sqlite_db, tiny_data, tmp_path, monkeypatch, reads
):
    monkeypatch.setattr(icgd_core.io.load, "_CHUNK_BYTES", 8 * 32 * 32 * 4, raising=True)
    job = _run(sqlite_db, tiny_data.path, _config(tiny_data), tmp_path / "s")
    assert job.status is JobStatus.SUCCEEDED, job.error
    assert len(reads) == 8


@pytest.mark.parametrize("step", [50.0, 10000.0])
def test_the_child_rechecks_the_geometry_before_loading(
    sqlite_db, tiny_data, tmp_path, reads, step
):
    config = _config(tiny_data, scan_step_A=step)
    detail = _user_error(_run(sqlite_db, tiny_data.path, config, tmp_path / "s"))
    assert detail.startswith("experiment.scan_step_A: ")
    assert reads == []


def test_the_child_rechecks_the_memory_before_loading(
    sqlite_db, tiny_data, tmp_path, reads, monkeypatch
):
    monkeypatch.setenv(MEMORY_LIMIT_ENV, str(2**26))
    detail = _user_error(_run(sqlite_db, tiny_data.path, _config(tiny_data), tmp_path / "s"))
    assert "the job needs about" in detail
    assert "a job may use at most 0.0625 GiB here" in detail
    assert reads == []


def test_negative_intensities_are_a_user_error(sqlite_db, tiny_data, tmp_path):
    path = tmp_path / "negative.h5"
    shutil.copy(tiny_data.path, path)
    with h5py.File(path, "r+") as f:
        cube = f["datacube"]
        cube[0, 0] = -np.abs(cube[0, 0])  # background subtracted too far: no signal left
    detail = _user_error(_run(sqlite_db, path, _config(tiny_data), tmp_path / "s"))
    assert "negative.h5" in detail
    assert str(tmp_path) not in detail


def test_data_calibration_cannot_use_are_a_user_error(sqlite_db, tiny_data, tmp_path):
    path = tmp_path / "small.h5"
    with h5py.File(tiny_data.path) as src, h5py.File(path, "w") as dst:
        dst["datacube"] = src["datacube"][:4, :4]  # calibration needs 5 x 5 positions
    detail = _user_error(_run(sqlite_db, path, _config(tiny_data), tmp_path / "s"))
    assert detail.startswith("calibration failed: scan_shape: (4, 4)")


def test_a_garbage_npy_header_is_a_user_error(sqlite_db, tiny_data, tmp_path):
    header = b"{'descr': 'zz9', 'fortran_order': False, 'shape': (8, 8, 32, 32), }"
    header += b" " * (-(10 + len(header) + 1) % 64) + b"\n"
    path = tmp_path / "garbage.npy"
    path.write_bytes(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + b"\0" * 64)
    detail = _user_error(_run(sqlite_db, path, _config(tiny_data), tmp_path / "s"))
    assert "garbage.npy" in detail
    assert str(tmp_path) not in detail


def test_a_reader_error_other_than_dataset_error_is_a_user_error(
    sqlite_db, tiny_data, tmp_path, monkeypatch
):
    def unparseable(path, *args, **kwargs):
        raise ValueError(f"unexpected token at byte 17 of {path}")

    monkeypatch.setattr("worker.child.load_dataset", unparseable)
    detail = _user_error(_run(sqlite_db, tiny_data.path, _config(tiny_data), tmp_path / "s"))
    assert detail.startswith(f"{tiny_data.path.name}: the file cannot be read")
    assert "unexpected token at byte 17" in detail
    assert str(tiny_data.path) not in detail


def test_an_internal_error_shows_a_reference_and_logs_the_traceback(
    sqlite_db, tiny_data, tmp_path, monkeypatch, caplog
):
    def broken(*args, **kwargs):
        raise RuntimeError("secret detail at /srv/icgd/internal")

    monkeypatch.setattr("worker.child.reconstruct", broken)
    with caplog.at_level(logging.ERROR, logger="icgd.worker.child"):
        job = _run(sqlite_db, tiny_data.path, _config(tiny_data), tmp_path / "s")
    assert job.status is JobStatus.FAILED
    assert job.error.kind is ErrorKind.SYSTEM_ERROR
    detail = job.error.detail
    for leak in ("RuntimeError", "secret", "/srv/icgd", ".py", "Traceback"):
        assert leak not in detail
    reference = re.search(r"reference ([0-9a-f]{12})", detail).group(1)
    logged = [r for r in caplog.records if reference in r.getMessage()]
    assert logged
    assert logged[0].exc_info[0] is RuntimeError


def test_a_child_whose_supervisor_is_gone_checkpoints_and_gives_the_job_back(
    sqlite_db, tiny_data, tmp_path
):
    # The spec names a supervisor that is not this process's parent (our own pid never is):
    # the child must see itself orphaned and give the job back (a checkpoint when it has one),
    # however long the schedule.
    import os

    url, store = sqlite_db
    dataset_id = add_ready_dataset(store, tiny_data.path)
    config = _config(tiny_data)
    config["schedule"] = {"A": 2, "B": 100_000, "C": 100_010, "final": 2}
    job = store.create_job("alice", dataset_id, config)
    assert store.claim("w1", 60).id == job.id
    spec = ChildSpec(url, str(tmp_path / "s"), job.id, "w1", 60.0, 0.05, 0, os.getpid())
    assert run_job(spec) == ChildExit.STOPPED
    back = store.get_job(job.id)
    assert (back.status, back.worker_id, back.result_path) == (JobStatus.QUEUED, None, None)
