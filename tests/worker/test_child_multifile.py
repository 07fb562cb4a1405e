"""The job child on a dataset of several files (issue #14 item 2): it loads the data file
whatever its place in the record, reads the .hdr declared as its header beside it, and never
one that is not a file of the dataset. The child runs in this process (`run_job`) against a
real SQLite store; the Merlin files are written byte for byte (test_io_formats_merlin)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from worker._protocol import ChildExit, ChildSpec
from worker.child import run_job
from worker.store import ErrorKind, Job, JobStatus

_spec = importlib.util.spec_from_file_location(
    "_merlin_writers", Path(__file__).parents[1] / "core" / "test_io_formats_merlin.py"
)
_merlin = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_merlin)


@pytest.fixture(scope="module")
def merlin_sim():
    """An 8x8-scan, 32-px simulation as Merlin counts (frames, experiment section)."""
    from icgd_core.simulate import ErrorCase, SimulationParams, simulate

    sim = simulate(
        ErrorCase.COMPRESS,
        SimulationParams(scan_shape=(8, 8), detector_px=32),
        np.random.default_rng(0),
    )
    frames = np.rint(sim.patterns.reshape(64, 32, 32) * 1e6).astype(np.uint16)
    return frames, sim.to_config().model_dump(mode="json")["experiment"]


def _write_pair(folder: Path, frames: np.ndarray, per_trigger: int = 8) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    mib = _merlin.write_mib(folder / "scan.mib", frames)
    hdr = _merlin.write_hdr(folder / "scan.hdr", frames=len(frames), per_trigger=per_trigger)
    return mib, hdr


def _entry(path: Path, role: str | None) -> dict:
    entry = {
        "name": path.name,
        "size": path.stat().st_size,
        "sha256": f"{role}-sha",
        "path": str(path),
    }
    if role is not None:
        entry["role"] = role
    return entry


def _run(sqlite_db, files: list[dict], experiment: dict, storage: Path) -> Job:
    url, store = sqlite_db
    dataset = store.create_dataset("alice", "merlin", files)
    store.update_dataset(dataset.id, "ready", info={"format": "mib"})
    config = {
        "experiment": dict(experiment),
        "engine": {"workers": 1},
        "schedule": {"A": 1, "B": 2, "C": 3, "final": 1},
        "mode": "gd",
    }
    job = store.create_job("alice", dataset.id, config)
    assert store.claim("w1", 60).id == job.id
    assert run_job(ChildSpec(url, str(storage), job.id, "w1", 60.0, 0.05, 0)) == ChildExit.SETTLED
    return store.get_job(job.id)


def test_the_data_file_is_loaded_wherever_it_is_listed(sqlite_db, merlin_sim, tmp_path):
    frames, experiment = merlin_sim
    mib, hdr = _write_pair(tmp_path / "ds", frames)
    note = tmp_path / "ds" / "notes.txt"
    note.write_text("beam current 5 pA")
    files = [_entry(hdr, "header"), _entry(note, "companion"), _entry(mib, "data")]
    job = _run(sqlite_db, files, experiment, tmp_path / "storage")
    assert job.status is JobStatus.SUCCEEDED, job.error
    import zarr

    group = zarr.open_group(job.result_path, mode="r")
    assert group.attrs["dataset_sha256"] == "data-sha"  # the data file's, not the first's
    assert group["positions/nominal"].shape == (64, 2)  # the 8 x 8 scan the .hdr gives


def test_an_hdr_beside_the_data_file_that_is_not_declared_is_not_read(
    sqlite_db, merlin_sim, tmp_path
):
    frames, experiment = merlin_sim
    mib, _ = _write_pair(tmp_path / "ds", frames)
    job = _run(sqlite_db, [_entry(mib, "data")], experiment, tmp_path / "storage")
    assert job.status is JobStatus.FAILED
    assert job.error.kind == ErrorKind.USER_ERROR
    assert "'scan.hdr'" in job.error.detail
    assert "not a header of this dataset" in job.error.detail
    assert str(tmp_path) not in job.error.detail


def test_a_declared_header_that_is_not_one_fails_naming_it(sqlite_db, merlin_sim, tmp_path):
    frames, experiment = merlin_sim
    mib, hdr = _write_pair(tmp_path / "ds", frames)
    hdr.write_bytes(b"not a header at all")
    job = _run(sqlite_db, [_entry(mib, "data"), _entry(hdr, "header")], experiment, tmp_path / "s")
    assert job.status is JobStatus.FAILED
    assert job.error.kind == ErrorKind.USER_ERROR
    assert "'scan.hdr' does not start with 'HDR'" in job.error.detail
    assert str(tmp_path) not in job.error.detail
