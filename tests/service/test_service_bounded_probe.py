"""The API process never reads user data beyond a signature: the dataset probe and value scan
run in a child bounded in CPU time, memory and wall-clock time (issue #10, item 1); the value
scan of an upload is a worker's verify step (issue #12, item 4)."""

from __future__ import annotations

import os
import resource
import zlib
from pathlib import Path

import h5py
import numpy as np
import pytest
from _service_testkit import datacube, example_config, h5_bytes, upload

from icgd_core.config import DataConfig
from service.ingest import finalize_dataset, probe_dataset
from service.settings import Settings
from worker.probe_runner import ProbeLimits, probe_limits, run_probe
from worker.store import open_store
from worker.verify import Verifier, VerifySettings


@pytest.fixture
def store(tmp_path: Path):
    opened = open_store(f"sqlite:///{(tmp_path / 'jobs.db').as_posix().lstrip('/')}")
    yield opened
    opened.close()


def _record(store, path: Path, metadata: dict | None = None):
    size = path.stat().st_size
    files = [{"name": "upload.h5", "size": size, "sha256": None, "path": str(path)}]
    return store.create_dataset("alice", "d", files, metadata or {})


def _dense_h5(path: Path, gib: int = 2, *, empty_end: bool = False) -> Path:
    """``gib`` GiB of counted uint16 frames (Poisson, 0.2 per pixel) in gzip chunks: about a
    tenth of that on disk and seconds of CPU to decompress and scan. Every chunk holds the
    same compressed bytes, written directly, so that making the file costs nothing.
    ``empty_end``: the last chunk's 8 frames are zero, which a value scan refuses."""
    rng = np.random.default_rng(0)
    chunk = rng.poisson(0.2, size=(8, 256, 256)).astype(np.uint16)
    packed = zlib.compress(chunk.tobytes(), 6)
    n = gib * 2**30 // chunk.nbytes
    with h5py.File(path, "w") as f:
        d = f.create_dataset(
            "datacube", shape=(8 * n, 256, 256), dtype="u2", chunks=chunk.shape, compression="gzip"
        )
        for i in range(n):
            d.id.write_direct_chunk((8 * i, 0, 0), packed)
        if empty_end:
            zeros = zlib.compress(np.zeros_like(chunk).tobytes(), 6)
            d.id.write_direct_chunk((8 * (n - 1), 0, 0), zeros)
    return path


def _cpu_self() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def test_a_normal_probe_equals_probe_file_and_runs_in_a_child(tmp_path):
    from icgd_core.io import probe_file

    path = tmp_path / "scan.h5"
    path.write_bytes(h5_bytes(tmp_path, datacube((4, 4))))
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    outcome = run_probe(path, "scan.h5", DataConfig(), values=True, limits=probe_limits(1000))
    assert outcome.reason is None
    expected = probe_file(path, DataConfig()).as_dict()
    assert outcome.info["scan_shape"] == list(expected["scan_shape"])
    assert outcome.info["pattern_shape"] == list(expected["pattern_shape"])
    assert outcome.info["n_frames"] == expected["n_frames"] == 16
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert after.ru_utime + after.ru_stime > children.ru_utime + children.ru_stime


def test_a_file_expensive_to_read_is_stopped_by_the_cpu_limit(store, tmp_path):
    path = _dense_h5(tmp_path / "counted.h5")
    record = _record(store, path)
    before = _cpu_self()
    limits = ProbeLimits(cpu_s=1, memory_bytes=2 * 2**30, wall_s=60)
    info, reason = probe_dataset(record, limits, values=True)
    assert info is None
    assert "upload.h5: reading the file took more than 1 s of CPU" in reason
    assert str(path) not in reason
    assert _cpu_self() - before < 1.0  # the reading happened elsewhere


def test_the_service_probes_lightly_and_the_worker_scan_is_bounded(store, tmp_path):
    path = _dense_h5(tmp_path / "counted.h5", empty_end=True)
    record = _record(store, path)
    store.update_dataset(record.id, "probing")
    # The service's probe reads no value: a value scan would refuse the empty frames at the
    # end (or run out of CPU first, as the worker's does below). The limit is generous because
    # the child's own imports cost CPU too.
    settings = Settings(storage_dir=tmp_path / "s", probe_cpu_s=30)
    probed = finalize_dataset(store, record.id, {}, settings)
    assert probed.status == "verifying", probed.reason
    assert probed.info["n_frames"] > 0
    done = Verifier(store, "w", VerifySettings(cpu_s=1)).verify_next()
    assert done.status == "invalid"
    assert "took more than 1 s of CPU" in done.reason


def test_the_memory_limit_makes_the_dataset_invalid_not_a_crash(store, tmp_path):
    path = tmp_path / "huge_frame.h5"
    with h5py.File(path, "w") as f:  # one 64 MiB frame: reading and scanning it needs more
        f.create_dataset("datacube", data=np.ones((1, 4096, 4096), "f4"))
    record = _record(store, path)
    limits = ProbeLimits(cpu_s=60, memory_bytes=300 * 2**20, wall_s=120)
    info, reason = probe_dataset(record, limits, values=True)
    assert info is None
    assert "memory" in reason
    assert "0.293 GiB" in reason


def test_a_reader_that_never_returns_is_killed_after_the_wall_clock_limit(tmp_path):
    fifo = tmp_path / "stuck.npy"
    os.mkfifo(fifo)  # opening it for reading blocks until a writer comes: none will
    limits = ProbeLimits(cpu_s=30, memory_bytes=2 * 2**30, wall_s=1.5)
    outcome = run_probe(fifo, "stuck.npy", DataConfig(format="npy"), values=True, limits=limits)
    assert outcome.info is None
    assert outcome.reason.startswith("stuck.npy: reading the file took more than 1.5 s")


def test_default_limits_scale_with_the_stored_size():
    small, big, huge = (probe_limits(n) for n in (0, 10 * 2**30, 10**15))
    assert (small.cpu_s, big.cpu_s, huge.cpu_s) == (30.0, 230.0, 3600.0)
    assert small.memory_bytes == 2 * 2**30
    assert big.wall_s == 2 * 230.0 + 60
    assert probe_limits(0, cpu_s=5, memory_bytes=2**28, wall_s=7) == ProbeLimits(5, 2**28, 7)


def test_the_api_process_neither_probes_nor_scans_an_upload(live, tmp_path, monkeypatch):
    import icgd_core.io

    def refuse(*args, **kwargs):
        raise AssertionError("user data read in the API process")

    monkeypatch.setattr(icgd_core.io, "probe_file", refuse)
    monkeypatch.setattr(icgd_core.io, "check_values", refuse)
    stack = datacube((3, 5)).reshape(15, 64, 64)
    with live.client() as c:
        doc = upload(
            c, {"stack.h5": h5_bytes(tmp_path, stack)}, metadata={"data": {"scan_shape": [3, 5]}}
        )
        assert doc["status"] == "ready", doc["reason"]
        config = example_config(data={"scan_shape": [5, 3]})  # differs: probed again
        r = c.post("/v1/jobs", json={"dataset_id": doc["id"], "config": config})
        assert r.status_code == 201, r.text
        config = example_config(data={"scan_shape": [4, 4]})
        r = c.post("/v1/jobs", json={"dataset_id": doc["id"], "config": config})
        assert r.status_code == 422
        assert r.json()["errors"][0]["loc"][:3] == ["body", "config", "data"]
        assert "stack.h5" in r.json()["detail"]
        assert str(live.storage) not in r.json()["detail"]
