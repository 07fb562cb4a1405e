"""The two critical reproductions of the file-read hole, through a real ``icgd serve``.

An HDF5 upload whose positions dataset keeps its bytes in another file (HDF5 external raw
storage, or a virtual dataset) made the loader read that file: the server's own job store
(``STORAGE/icgd.db``) or another user's upload landed in the results' ``positions/nominal``,
and closing the database file from a job process dropped SQLite's locks, so its ``-wal`` and
``-shm`` files were deleted while the server wrote to them and every later job failed.

Each attack is tried both ways a user could aim it: as the dataset's own ``metadata.data``
(the probe reads the positions) and as a job's ``config.data`` on a clean dataset (the job
submission re-probes). The service must refuse every one before a job exists, name what it
refused, show no server path, and go on serving: a normal job afterwards succeeds, the
database keeps its files, and a dataset created after the attack survives a kill -9 and a
restart.
"""

from __future__ import annotations

import hashlib
import os
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import h5py
import httpx
import numpy as np
import pytest
from _serve import ServeProcess, start_serve

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from _service_testkit import declare, upload

pytestmark = pytest.mark.slow

SCAN = (8, 8)
N = SCAN[0] * SCAN[1]


@pytest.fixture(scope="module")
def simulation():
    from icgd_core.simulate import ErrorCase, SimulationParams, simulate

    params = SimulationParams(
        scan_shape=SCAN, detector_px=32, detector_pixel_mrad=3.795, scan_step_A=0.3
    )
    return simulate(ErrorCase.NONE, params, np.random.default_rng(7))


def _clean_h5(path: Path, sim) -> Path:
    from icgd_core.simulate.writer import write_simulation_h5

    return write_simulation_h5(sim, path)


def _with_external_positions(path: Path, sim, target: Path) -> Path:
    """A valid dataset plus ``/positions_attack``: (N, 2) float64 stored in ``target``."""
    _clean_h5(path, sim)
    with h5py.File(path, "a") as f:
        f.create_dataset(
            "positions_attack", shape=(N, 2), dtype="<f8", external=[(str(target), 0, N * 16)]
        )
    return path


def _with_virtual_positions(path: Path, sim, target: Path, name: str) -> Path:
    """A valid dataset plus ``/positions_attack``: a virtual dataset over ``target[name]``."""
    _clean_h5(path, sim)
    layout = h5py.VirtualLayout(shape=(N, 2), dtype="<f8")
    layout[:] = h5py.VirtualSource(str(target), name, shape=(N, 2))
    with h5py.File(path, "a") as f:
        f.create_virtual_dataset("positions_attack", layout, fillvalue=0)
    return path


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Iterator[ServeProcess]:
    storage = tmp_path_factory.mktemp("critical") / "storage"
    with start_serve(storage, workers=1) as server:
        yield server


def _config(sim, **data) -> dict:
    config = sim.to_config().model_dump(mode="json")
    config["schedule"] = {"A": 2, "B": 4, "C": 6, "final": 2}
    config["calibration"] = {**config["calibration"], "enabled": False}
    config["data"] = {**config["data"], **data}
    return config


def _wait_job(c: httpx.Client, url: str, timeout_s: float = 240) -> dict:
    deadline = time.monotonic() + timeout_s
    while (doc := c.get(url).json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, doc  # a hang guard, not a timing assertion
        time.sleep(0.1)
    return doc


def _secrets(server: ServeProcess) -> list[bytes]:
    """Bytes that must never leave the server: the database file, and server paths."""
    db = server.storage / "icgd.db"
    return [db.read_bytes()[:64], str(server.storage.resolve()).encode()]


def _assert_refused(response: httpx.Response, server: ServeProcess) -> str:
    text = response.text
    for secret in _secrets(server):
        assert secret.decode(errors="ignore") not in text
    assert "Traceback" not in text
    return text


def _attack_files(served: ServeProcess, sim, tmp: Path, victim_h5: Path) -> dict[str, Path]:
    db = served.storage / "icgd.db"
    assert db.exists()
    return {
        "external storage on the job store": _with_external_positions(tmp / "ext-db.h5", sim, db),
        "external storage on the job store (relative)": _with_external_positions(
            tmp / "ext-rel.h5", sim, Path("../../icgd.db")
        ),
        "virtual dataset over another upload": _with_virtual_positions(
            tmp / "vds.h5", sim, victim_h5, "positions_true"
        ),
    }


def _victim_path(served: ServeProcess, dataset_id: str) -> Path:
    """Where the victim's upload lies on the server (what the old ``info.path`` leaked)."""
    found = [p for p in (served.storage / "datasets").rglob("victim.h5")]
    assert len(found) == 1, found
    return found[0]


def test_positions_from_outside_the_file_are_refused_and_the_service_survives(
    served, simulation, tmp_path
):
    sim = simulation
    with httpx.Client(base_url=served.url, timeout=60) as c:
        victim = upload(c, {"victim.h5": _clean_h5(tmp_path / "victim.h5", sim).read_bytes()})
        assert victim["status"] == "ready", victim["reason"]
        attacks = _attack_files(served, sim, tmp_path, _victim_path(served, victim["id"]))
        data = {"positions_path": "/positions_attack"}

        for what, path in attacks.items():
            # 1. as the dataset's own reading instructions: the probe reads the positions
            doc = upload(c, {path.name: path.read_bytes()}, metadata={"data": data})
            assert doc["status"] == "invalid", (what, doc)
            reason = doc["reason"]
            assert "positions_attack" in reason, (what, reason)
            assert "outside" in reason or "external" in reason or "virtual" in reason, reason
            assert str(served.storage.resolve()) not in reason, reason
            # a job on the invalid dataset is refused before it exists
            r = c.post("/v1/jobs", json={"dataset_id": doc["id"], "config": _config(sim, **data)})
            assert r.status_code in (409, 422), (what, r.status_code, r.text)
            _assert_refused(r, served)

            # 2. a clean-looking dataset, the attack in the job's config
            plain = upload(c, {f"plain-{path.name}": path.read_bytes()})
            assert plain["status"] == "ready", (what, plain["reason"])
            r = c.post("/v1/jobs", json={"dataset_id": plain["id"], "config": _config(sim, **data)})
            assert r.status_code == 422, (what, r.status_code, r.text)
            text = _assert_refused(r, served)
            assert "positions_attack" in text, text

        # nothing of the database or the victim's positions went into any job
        assert c.get("/v1/jobs").json()["items"] == []

        # the service still works: a normal job succeeds, and the database keeps its files
        r = c.post("/v1/jobs", json={"dataset_id": victim["id"], "config": _config(sim)})
        assert r.status_code == 201, r.text
        done = _wait_job(c, r.json()["links"]["self"])
        assert done["status"] == "succeeded", done["error"]
        db = served.storage / "icgd.db"
        assert db.exists(), sorted(os.listdir(served.storage))
        assert Path(f"{db}-wal").exists(), sorted(os.listdir(served.storage))


def test_a_dataset_created_after_the_attacks_survives_kill_and_restart(
    served, simulation, tmp_path
):
    sim = simulation
    data = _clean_h5(tmp_path / "after.h5", sim).read_bytes()
    with httpx.Client(base_url=served.url, timeout=60) as c:
        attack = _with_external_positions(tmp_path / "late.h5", sim, served.storage / "icgd.db")
        data_hint = {"data": {"positions_path": "/positions_attack"}}
        doc = upload(c, {attack.name: attack.read_bytes()}, metadata=data_hint)
        assert doc["status"] == "invalid"
        after = upload(c, {"after.h5": data})
        assert after["status"] == "ready", after["reason"]
    os.kill(served.proc.pid, signal.SIGKILL)
    served.proc.wait(timeout=30)
    with (
        start_serve(served.storage, workers=0) as again,
        httpx.Client(base_url=again.url, timeout=60) as c,
    ):
        doc = c.get(f"/v1/datasets/{after['id']}").json()
        assert doc["status"] == "ready", doc
        assert doc["files"][0]["sha256"] == hashlib.sha256(data).hexdigest()
        # and the store still takes writes
        fresh = declare(c, {"fresh.h5": data})
        assert c.get(f"/v1/datasets/{fresh['id']}").json()["status"] == "uploading"
