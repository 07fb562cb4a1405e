"""The worker's verify step end to end (issue #12, item 4): a real API-only ``icgd serve`` and,
started only once the uploads have been seen ``verifying``, a real ``python -m worker`` on the
same storage. An upload with a NaN frame turns ``invalid`` naming the frame, and the job
submitted on it fails with that reason; a clean upload turns ``ready`` and the job submitted
while it was ``verifying`` runs to the end; the client's wait treats ``verifying`` as not yet
ready."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from _serve import ServeProcess, start_serve

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from _service_testkit import checksum, declare, patch, wait_dataset

from icgd.client import Client, ClientOptions, DatasetInvalid, IcgdError, UploadOptions

pytestmark = pytest.mark.slow

_HANG_GUARD_S = 300.0  # bounds the waits only: never a condition of the test


@pytest.fixture(scope="module")
def api_only(tmp_path_factory) -> Iterator[ServeProcess]:
    storage = tmp_path_factory.mktemp("verify") / "storage"
    with start_serve(storage, workers=0) as server:
        yield server
    assert server.proc.returncode == 0, server.output()


@pytest.fixture(scope="module")
def simulation(tmp_path_factory):
    """A small simulated scan (8 × 8 positions, 32-pixel detector) as HDF5 bytes, clean and
    with NaN in one pixel of file frame 19 (row 2, column 3)."""
    import h5py

    from icgd_core.simulate import ErrorCase, SimulationParams, simulate
    from icgd_core.simulate.writer import write_simulation_h5

    sim = simulate(
        ErrorCase.COMPRESS,
        SimulationParams(scan_shape=(8, 8), detector_px=32),
        np.random.default_rng(0),
    )
    folder = tmp_path_factory.mktemp("data")
    clean = write_simulation_h5(sim, folder / "clean.h5")
    broken = write_simulation_h5(sim, folder / "broken.h5")
    with h5py.File(broken, "r+") as f:
        f["datacube"][2, 3, 16, 16] = np.nan
    return sim, clean.read_bytes(), broken.read_bytes()


def _upload(c: httpx.Client, name: str, data: bytes) -> dict:
    doc = declare(c, {name: data})
    r = patch(c, doc["files"][0]["upload_url"], 0, data, checksum(data))
    assert r.status_code == 204, r.text
    return wait_dataset(c, doc["id"], until=("verifying", "ready", "invalid"))


def _submit(c: httpx.Client, dataset_id: str, sim) -> dict:
    config = sim.to_config().model_dump(mode="json")
    config["schedule"] = {"A": 2, "B": 4, "C": 6, "final": 2}
    config["engine"] = {**config["engine"], "workers": 1}
    r = c.post("/v1/jobs", json={"dataset_id": dataset_id, "config": config})
    assert r.status_code == 201, r.text
    return r.json()


def _wait_job(c: httpx.Client, job_id: str) -> dict:
    deadline = time.monotonic() + _HANG_GUARD_S
    while True:
        doc = c.get(f"/v1/jobs/{job_id}").json()
        if doc["status"] in ("succeeded", "failed", "cancelled"):
            return doc
        assert time.monotonic() < deadline, f"job still {doc['status']}"
        time.sleep(0.2)


def _worker(server: ServeProcess) -> subprocess.Popen:
    """``python -m worker`` on the server's storage and database (a worker host of its own)."""
    with open(server.storage.parent / "worker.log", "ab") as log:  # the child keeps its copy
        return subprocess.Popen(
            [sys.executable, "-m", "worker", "--storage", str(server.storage), "--poll-s", "0.2"],
            stdout=log,
            stderr=subprocess.STDOUT,
        )


def test_uploads_wait_verifying_for_a_worker_then_turn_ready_or_invalid(
    api_only, simulation, tmp_path
) -> None:
    sim, clean, broken = simulation
    options = ClientOptions(
        resume_file=tmp_path / "resume.json", upload=UploadOptions(ready_timeout_s=1.0)
    )
    with (
        httpx.Client(base_url=api_only.url, timeout=60) as c,
        Client(api_only.url, options=options) as cl,
    ):
        good = _upload(c, "clean.h5", clean)
        bad = _upload(c, "broken.h5", broken)
        assert (good["status"], bad["status"]) == ("verifying", "verifying"), (good, bad)
        assert bad["reason"] is None  # the service read no value of it
        waiting = _submit(c, good["id"], sim)
        doomed = _submit(c, bad["id"], sim)
        assert (waiting["status"], doomed["status"]) == ("queued", "queued")
        with pytest.raises(IcgdError, match=r"still 'verifying'.*scanning every value"):
            cl.wait_ready(good["id"])  # no worker yet: not ready, however long one waits
        worker = _worker(api_only)
        try:
            slow = Client(api_only.url, options=ClientOptions(resume_file=tmp_path / "r2.json"))
            with slow:
                ready = slow.wait_ready(good["id"])
                with pytest.raises(DatasetInvalid) as refused:
                    slow.wait_ready(bad["id"])
            ran = _wait_job(c, waiting["id"])
            failed = _wait_job(c, doomed["id"])
        finally:
            worker.terminate()
            worker.wait(60)
    assert ready.status == "ready"
    assert ready.info["values_checked"] is True
    assert "file frame 19" in refused.value.reason
    assert "broken.h5" in refused.value.reason
    assert str(api_only.storage) not in refused.value.reason
    assert ran["status"] == "succeeded", ran["error"]
    assert failed["status"] == "failed"
    assert failed["error"]["kind"] == "user_error"
    assert "file frame 19" in failed["error"]["detail"]
    assert worker.returncode == 0
