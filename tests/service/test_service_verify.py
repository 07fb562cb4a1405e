"""The full value scan of an upload is a worker's verify step (issue #12, item 4): the service
checks the sha256 and probes the format, the dataset is ``verifying`` until a worker has
scanned its values, jobs may be submitted meanwhile and wait, and fail with the dataset's
reason when the scan refuses it. Here the worker's step is a real ``Verifier`` the test runs
when it chooses, against the server's own store."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _service_testkit import (
    checksum,
    datacube,
    declare,
    example_config,
    h5_bytes,
    live_server,
    patch,
    upload,
    wait_dataset,
)

from worker.verify import Verifier


@pytest.fixture
def unverified(tmp_path: Path):
    """A server with no worker: uploads stay ``verifying`` until the test verifies them."""
    with live_server(tmp_path / "storage", verifier=False) as server:
        yield server


def _verifying_upload(c, data: bytes) -> dict:
    """Upload ``data`` as ``a.h5``; its document once the service has checked it."""
    doc = declare(c, {"a.h5": data})
    r = patch(c, doc["files"][0]["upload_url"], 0, data, checksum(data))
    assert r.status_code == 204, r.text
    return wait_dataset(c, doc["id"], until=("verifying", "invalid", "ready"))


def _nan_cube() -> np.ndarray:
    cube = datacube()
    cube[2, 1, 30, 30] = np.nan  # file frame 2 * 4 + 1 = 9
    return cube


def test_an_upload_is_verifying_until_a_worker_scanned_it(unverified, tmp_path) -> None:
    with unverified.client() as c:
        doc = _verifying_upload(c, h5_bytes(tmp_path, datacube()))
        assert doc["status"] == "verifying", doc["reason"]
        assert doc["info"]["scan_shape"] == [4, 4]  # the light probe's findings are there
        assert "values_checked" not in doc["info"]
        assert (
            c.get("/v1/datasets", params={"status": "verifying"}).json()["items"][0]["id"]
            == (doc["id"])
        )
        done = Verifier(unverified.store, "w").verify_next()
        assert done.id == doc["id"]
        after = c.get(f"/v1/datasets/{doc['id']}").json()
    assert after["status"] == "ready"
    assert after["info"]["values_checked"] is True
    assert after["info"]["scan_shape"] == [4, 4]


def test_a_nan_frame_is_named_once_the_worker_scanned_it(unverified, tmp_path) -> None:
    with unverified.client() as c:
        doc = _verifying_upload(c, h5_bytes(tmp_path, _nan_cube()))
        assert doc["status"] == "verifying", doc["reason"]  # the service read no value
        r = c.post("/v1/jobs", json={"dataset_id": doc["id"], "config": example_config()})
        assert r.status_code == 201, r.text  # submitted at once: the user need not poll
        job = r.json()
        assert job["status"] == "queued"
        assert unverified.store.claim("w", 30) is None  # no worker may start it yet
        Verifier(unverified.store, "w").verify_next()
        invalid = c.get(f"/v1/datasets/{doc['id']}").json()
        failed = c.get(f"/v1/jobs/{job['id']}").json()
        again = c.post("/v1/jobs", json={"dataset_id": doc["id"], "config": example_config()})
    assert invalid["status"] == "invalid"
    assert "file frame 9" in invalid["reason"]
    assert "a.h5" in invalid["reason"]
    assert str(unverified.storage) not in invalid["reason"]
    assert failed["status"] == "failed"
    assert failed["error"]["kind"] == "user_error"
    assert "file frame 9" in failed["error"]["detail"]
    assert str(unverified.storage) not in failed["error"]["detail"]
    assert again.status_code == 409
    assert "invalid" in again.json()["detail"]


def test_a_job_submitted_while_verifying_is_claimed_once_ready(unverified, tmp_path) -> None:
    with unverified.client() as c:
        doc = _verifying_upload(c, h5_bytes(tmp_path, datacube()))
        r = c.post("/v1/jobs", json={"dataset_id": doc["id"], "config": example_config()})
        assert r.status_code == 201, r.text
    assert unverified.store.claim("w", 30) is None
    Verifier(unverified.store, "w").verify_next()
    claimed = unverified.store.claim("w", 30)
    assert claimed.id == r.json()["id"]


def test_a_light_probe_failure_is_invalid_at_once(unverified, tmp_path) -> None:
    with unverified.client() as c:
        doc = _verifying_upload(c, h5_bytes(tmp_path, np.ones((64, 64), np.float32)))
    assert doc["status"] == "invalid"  # no worker ran: the service's own probe refused it
    assert doc["reason"]


def test_with_a_worker_the_upload_helper_sees_it_ready(live, tmp_path) -> None:
    with live.client() as c:
        doc = upload(c, {"a.h5": h5_bytes(tmp_path, datacube())})
    assert doc["status"] == "ready", doc["reason"]
    assert doc["info"]["values_checked"] is True


def test_the_schema_lists_verifying(live) -> None:
    with live.client() as c:
        schema = c.get("/openapi.json").json()
    assert "verifying" in schema["components"]["schemas"]["DatasetStatus"]["enum"]
