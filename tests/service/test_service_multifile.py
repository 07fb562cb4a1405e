"""Datasets of several files through the service (issue #14 item 2): roles inferred or given
at declaration, a file with no role refused (422 naming it), the data file probed and loaded
wherever it is listed, its Merlin .hdr read beside it in the dataset's own folder.

A real server on loopback; the job is run by the worker's child in this process (`run_job`)
against the server's own store and storage folder. The Merlin files are written byte for byte
by test_io_formats_merlin's writers."""

from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

import numpy as np
import pytest
from _service_testkit import datacube, h5_bytes, upload, wait_dataset

from worker._protocol import ChildExit, ChildSpec
from worker.child import run_job

_spec = importlib.util.spec_from_file_location(
    "_merlin_writers", Path(__file__).parents[1] / "core" / "test_io_formats_merlin.py"
)
_merlin = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_merlin)


@pytest.fixture(scope="module")
def merlin_pair(tmp_path_factory) -> tuple[dict[str, bytes], dict]:
    """An 8x8-scan, 32-px simulation as a Merlin .mib + .hdr (bytes), and its experiment."""
    from icgd_core.simulate import ErrorCase, SimulationParams, simulate

    sim = simulate(
        ErrorCase.COMPRESS,
        SimulationParams(scan_shape=(8, 8), detector_px=32),
        np.random.default_rng(0),
    )
    frames = np.rint(sim.patterns.reshape(64, 32, 32) * 1e6).astype(np.uint16)
    folder = tmp_path_factory.mktemp("merlin")
    mib = _merlin.write_mib(folder / "scan.mib", frames)
    hdr = _merlin.write_hdr(folder / "scan.hdr", frames=64, per_trigger=8)
    experiment = sim.to_config().model_dump(mode="json")["experiment"]
    return {"scan.mib": mib.read_bytes(), "scan.hdr": hdr.read_bytes()}, experiment


def _decl(name: str, data: bytes, role: str | None = None) -> dict:
    out = {"name": name, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    if role is not None:
        out["role"] = role
    return out


def _post(client, files: dict[str, bytes], roles: dict[str, str] | None = None):
    roles = roles or {}
    body = {
        "name": "multi",
        "files": [_decl(n, d, roles.get(n)) for n, d in files.items()],
        "metadata": {},
    }
    return client.post("/v1/datasets", json=body)


def _roles(doc: dict) -> dict[str, str]:
    return {f["name"]: f["role"] for f in doc["files"]}


@pytest.mark.parametrize("order", [["scan.hdr", "scan.mib"], ["scan.mib", "scan.hdr"]])
def test_a_merlin_pair_in_either_order_is_ready_and_reconstructs(live, merlin_pair, order):
    pair, experiment = merlin_pair
    files = {name: pair[name] for name in order}  # declared and uploaded in this order
    with live.client() as c:
        doc = upload(c, files)
        assert doc["status"] == "ready", doc["reason"]
        assert _roles(doc) == {"scan.mib": "data", "scan.hdr": "header"}
        assert doc["files"][0]["name"] == "scan.mib"  # the record lists the data file first
        assert doc["info"]["format"] == "mib"
        assert doc["info"]["scan_shape"] == [8, 8]  # from the .hdr: 64 frames, 8 per trigger
        assert doc["info"]["path"] == "scan.mib"
        assert str(live.storage) not in str(doc)
        config = {
            "experiment": experiment,
            "engine": {"workers": 1},
            "schedule": {"A": 1, "B": 2, "C": 3, "final": 1},
            "mode": "gd",
        }
        r = c.post("/v1/jobs", json={"dataset_id": doc["id"], "config": config})
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        assert live.store.claim("w1", 60).id == job_id
        spec = ChildSpec(live.settings.store_url, str(live.storage), job_id, "w1", 60.0, 0.05, 0)
        assert run_job(spec) == ChildExit.SETTLED
        job = c.get(f"/v1/jobs/{job_id}").json()
        assert job["status"] == "succeeded", job
    folder = Path(live.store.get_dataset(doc["id"]).files[0]["path"]).parent
    assert sorted(p.name for p in folder.iterdir()) == ["scan.hdr", "scan.mib"]


def test_an_unrelated_file_is_refused_naming_it(live, merlin_pair):
    pair, _ = merlin_pair
    with live.client() as c:
        r = _post(c, {**pair, "notes.txt": b"beam current 5 pA"})
        assert r.status_code == 422, r.text
        problem = r.json()
        assert "'notes.txt' plays no role" in problem["detail"]
        assert problem["errors"][0]["loc"] == ["body", "files", 2, "role"]
        assert c.get("/v1/datasets").json()["items"] == []  # nothing was created
        # declared as a companion, it is kept with the dataset and never read
        doc = upload_with_roles(
            c, {**pair, "notes.txt": b"beam current 5 pA"}, {"notes.txt": "companion"}
        )
        assert doc["status"] == "ready", doc["reason"]
        assert _roles(doc)["notes.txt"] == "companion"


def upload_with_roles(client, files: dict[str, bytes], roles: dict[str, str]) -> dict:
    from _service_testkit import checksum, patch

    r = _post(client, files, roles)
    assert r.status_code == 201, r.text
    doc = r.json()
    for entry in doc["files"]:
        data = files[entry["name"]]
        assert patch(client, entry["upload_url"], 0, data, checksum(data)).status_code == 204
    return wait_dataset(client, doc["id"])


def test_two_data_files_are_refused_unless_roles_say_which(live, tmp_path):
    a = h5_bytes(tmp_path, datacube((4, 4), seed=1))
    b = h5_bytes(tmp_path, datacube((2, 2), seed=2))
    with live.client() as c:
        r = _post(c, {"a.h5": a, "b.h5": b})
        assert r.status_code == 422, r.text
        assert "'a.h5' and 'b.h5' are both data files" in r.json()["detail"]
        assert r.json()["errors"][0]["loc"] == ["body", "files", 1, "role"]
        r = _post(c, {"a.h5": a, "b.h5": b}, {"b.h5": "data", "a.h5": "data"})
        assert r.status_code == 422
        assert "exactly one data file" in r.json()["detail"]
        doc = upload_with_roles(c, {"a.h5": a, "b.h5": b}, {"a.h5": "companion", "b.h5": "data"})
        assert doc["status"] == "ready", doc["reason"]
        assert _roles(doc) == {"a.h5": "companion", "b.h5": "data"}
        assert doc["info"]["scan_shape"] == [2, 2]  # b.h5 was probed, listed second or not
        assert doc["info"]["path"] == "b.h5"


def test_a_header_the_reader_would_not_pair_is_refused(live, merlin_pair):
    pair, _ = merlin_pair
    with live.client() as c:
        r = _post(c, {"scan.mib": pair["scan.mib"], "other.hdr": pair["scan.hdr"]})
        assert r.status_code == 422
        assert "'other.hdr' plays no role" in r.json()["detail"]
        r = _post(c, pair, {"scan.hdr": "companion"})
        assert r.status_code == 422
        assert "role 'header'" in r.json()["detail"]
        r = _post(c, {"scan.hdr": pair["scan.hdr"]})  # its .mib is missing
        assert r.status_code == 422
        assert "'scan.mib'" in r.json()["detail"]


def test_a_header_that_is_not_a_merlin_header_makes_the_dataset_invalid(live, merlin_pair):
    pair, _ = merlin_pair
    with live.client() as c:
        doc = upload(c, {"scan.mib": pair["scan.mib"], "scan.hdr": b"no header here\n"})
    assert doc["status"] == "invalid"
    assert "'scan.hdr' does not start with 'HDR'" in doc["reason"]
    assert str(live.storage) not in doc["reason"]


def test_a_single_file_dataset_is_unchanged(live, tmp_path):
    with live.client() as c:
        doc = upload(c, {"frames": h5_bytes(tmp_path, datacube((4, 4)))})
    assert doc["status"] == "ready", doc["reason"]
    assert _roles(doc) == {"frames": "data"}


@pytest.mark.parametrize("given", ["scan.mib", "scan.hdr"])
def test_a_registered_mib_lists_its_hdr_as_its_header(tmp_path, merlin_pair, given):
    from _service_testkit import live_server

    pair, _ = merlin_pair
    root = tmp_path / "instrument"
    root.mkdir()
    for name, data in pair.items():
        (root / name).write_bytes(data)
    (root / "unrelated.hdr").write_bytes(pair["scan.hdr"])
    body = {"name": "in place", "source": {"path": str(root / given)}}
    with (
        live_server(tmp_path / "storage", allowed_source_roots=[root]) as server,
        server.client() as c,
    ):
        r = c.post("/v1/datasets", json=body)
        assert r.status_code == 201, r.text
        doc = wait_dataset(c, r.json()["id"])
    assert doc["status"] == "ready", doc["reason"]
    assert _roles(doc) == {"scan.mib": "data", "scan.hdr": "header"}
    assert doc["info"]["scan_shape"] == [8, 8]
