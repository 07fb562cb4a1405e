"""Uploads never get stuck: a stop of the server after the last chunk is stored but before the
upload is completed leaves offset == length (clients send nothing more); the next HEAD, PATCH
or GET, or the next start of the server, completes it and the dataset is verified."""

from __future__ import annotations

import time
from pathlib import Path

from _service_testkit import TUS, datacube, declare, h5_bytes, live_server, patch, wait_dataset

from worker.store import JobStore


def _store_without_completing(store: JobStore, dataset_id: str, data: bytes) -> str:
    """What a crash between ``advance_upload`` and ``complete_upload`` leaves behind: every
    byte in the part file, the offset at the length, the upload not complete."""
    (upload,) = store.list_uploads(dataset_id)
    Path(upload.path).write_bytes(data)
    assert store.advance_upload(upload.id, 0, len(data))
    stuck = store.get_upload(upload.id)
    assert stuck is not None
    assert stuck.offset == stuck.length
    assert stuck.completed is None
    return upload.id


def test_head_completes_a_fully_received_upload(live, tmp_path):
    data = h5_bytes(tmp_path, datacube())
    with live.client() as c:
        doc = declare(c, {"scan.h5": data})
        upload_id = _store_without_completing(live.store, doc["id"], data)
        r = c.head(doc["files"][0]["upload_url"], headers=TUS)
        assert r.status_code == 200
        assert r.headers["Upload-Offset"] == str(len(data))
        # the upload is complete once the HEAD is answered: before any GET, which completes too
        assert live.store.get_upload(upload_id).completed is not None
        assert _wait_status(live.store, doc["id"], ("ready", "invalid")) == "ready"


def test_an_empty_patch_at_the_end_completes_it(live, tmp_path):
    data = h5_bytes(tmp_path, datacube())
    with live.client() as c:
        doc = declare(c, {"scan.h5": data})
        upload_id = _store_without_completing(live.store, doc["id"], data)
        r = patch(c, doc["files"][0]["upload_url"], len(data), b"")
        assert r.status_code == 204, r.text
        assert live.store.get_upload(upload_id).completed is not None  # no GET has run yet
        assert _wait_status(live.store, doc["id"], ("ready", "invalid")) == "ready"


def test_get_dataset_completes_it(live, tmp_path):
    data = h5_bytes(tmp_path, datacube())
    with live.client() as c:
        doc = declare(c, {"scan.h5": data})
        _store_without_completing(live.store, doc["id"], data)
        assert wait_dataset(c, doc["id"])["status"] == "ready"


def test_a_restart_completes_fully_received_uploads(tmp_path):
    storage = tmp_path / "storage"
    data = h5_bytes(tmp_path, datacube())
    with live_server(storage) as first, first.client() as c:
        stuck = declare(c, {"scan.h5": data})
        _store_without_completing(first.store, stuck["id"], data)
        half = declare(c, {"other.h5": data})  # really unfinished: stays uploading
        assert patch(c, half["files"][0]["upload_url"], 0, data[:100]).status_code == 204
    with live_server(storage) as second, second.client() as c:
        assert _wait_status(second.store, stuck["id"], ("ready", "invalid")) == "ready"
        assert c.get(f"/v1/datasets/{half['id']}").json()["status"] == "uploading"


def _wait_status(store: JobStore, dataset_id: str, wanted: tuple[str, ...]) -> str:
    """Poll the store (not the API, whose GET would complete the upload itself)."""
    deadline = time.monotonic() + 30
    while True:
        status = store.get_dataset(dataset_id).status.value
        if status in wanted:
            return status
        assert time.monotonic() < deadline, f"dataset still {status}"
        time.sleep(0.05)
