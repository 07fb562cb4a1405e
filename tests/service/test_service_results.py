"""Results against a real server: the manifest, the zarr store read over HTTP by zarr itself,
byte ranges, key validation, the streamed zip and the previews."""

from __future__ import annotations

import io
import socket
import zipfile

import httpx
import numpy as np
import pytest
import zarr
from _service_testkit import ready_dataset, run_as_worker, submit


@pytest.fixture
def finished(live, tmp_path) -> tuple[dict, dict]:
    """A succeeded job with results: (job document, the arrays written)."""
    with live.client() as c:
        job = submit(c, ready_dataset(c, tmp_path)["id"])
        arrays = run_as_worker(live.store, job["id"], live.storage)
        return c.get(job["links"]["self"]).json(), arrays


def test_manifest_lists_arrays_and_links(live, finished):
    job, _arrays = finished
    with live.client() as c:
        manifest = c.get(job["links"]["results"]).json()
    by_key = {a["key"]: a for a in manifest["arrays"]}
    assert by_key["object"]["shape"] == [40, 40]
    assert by_key["object"]["dtype"] == "complex64"
    assert by_key["positions/final"]["shape"] == [16, 2]
    assert manifest["complete"] is True
    assert manifest["attributes"]["stage"] == "stage4"
    assert set(manifest["previews"]) == {"phase"}
    assert manifest["links"]["zarr"] == job["links"]["zarr"]


def test_zarr_opens_over_http(live, finished):
    job, arrays = finished
    group = zarr.open_group(job["links"]["zarr"], mode="r")
    for key, expected in arrays.items():
        np.testing.assert_array_equal(group[key][:], expected)
    assert group.attrs["stage"] == "stage4"


def test_zarr_opens_over_http_with_a_token(authed, tokens, tmp_path):
    with authed.client(tokens["alice"]) as c:
        job = submit(c, ready_dataset(c, tmp_path)["id"])
        arrays = run_as_worker(authed.store, job["id"], authed.storage)
        url = c.get(job["links"]["self"]).json()["links"]["zarr"]
    headers = {"Authorization": f"Bearer {tokens['alice']}"}
    group = zarr.open_group(url, mode="r", storage_options={"headers": headers})
    np.testing.assert_array_equal(group["positions/final"][:], arrays["positions/final"])
    other = {"Authorization": f"Bearer {tokens['bob']}"}
    with pytest.raises(FileNotFoundError):  # for another user the store is not there
        zarr.open_group(url, mode="r", zarr_format=3, storage_options={"headers": other})


def test_head_and_ranges(live, finished):
    job, _ = finished
    key = job["links"]["zarr"] + "/object/c/0/0"
    with live.client() as c:
        full = c.get(key)
        assert full.status_code == 200
        assert full.headers["accept-ranges"] == "bytes"
        body = full.content
        head = c.head(key)
        assert head.status_code == 200
        assert head.content == b""
        assert int(head.headers["content-length"]) == len(body)
        part = c.get(key, headers={"Range": "bytes=10-19"})
        assert part.status_code == 206
        assert part.content == body[10:20]
        assert part.headers["content-range"] == f"bytes 10-19/{len(body)}"
        assert c.get(key, headers={"Range": "bytes=-7"}).content == body[-7:]
        assert c.get(key, headers={"Range": f"bytes={len(body) - 3}-"}).content == body[-3:]
        bad = c.get(key, headers={"Range": f"bytes={len(body)}-"})
        assert bad.status_code == 416
        assert bad.headers["content-type"] == "application/problem+json"
        assert c.get(key, headers={"Range": "bytes=x-y"}).status_code == 400
        for hostile in ("bytes=" + "1" * 5000 + "-", "bytes=0-" + "9" * 20, "bytes=٣-٤"):
            r = c.get(key, headers={"Range": hostile.encode()})  # ASCII digits, int64 only
            assert r.status_code == 400, hostile
            assert r.headers["content-type"] == "application/problem+json"
        meta = c.get(job["links"]["zarr"] + "/zarr.json")
        assert meta.headers["content-type"] == "application/json"


def _raw_get(url: str, raw_path: str) -> int:
    """GET with the path sent exactly as given (clients normalise ``..`` away)."""
    u = httpx.URL(url)
    with socket.create_connection((u.host, u.port)) as s:
        s.sendall(
            f"GET {raw_path} HTTP/1.1\r\nHost: {u.host}\r\nConnection: close\r\n\r\n".encode()
        )
        reply = s.recv(200).decode()
    return int(reply.split()[1])


def test_keys_are_validated(live, finished):
    job, _ = finished
    base = httpx.URL(job["links"]["zarr"]).raw_path.decode()
    (live.storage / "secret.txt").write_text("no")
    for key in (
        "../x",
        "../../../secret.txt",
        "%2e%2e/%2e%2e/%2e%2e/secret.txt",
        "object/../../results.zarr/zarr.json",
        "./zarr.json",
        "/etc/passwd",
        "object//zarr.json",
        "object",
    ):
        assert _raw_get(live.url, f"{base}/{key}") == 404, key
    with live.client() as c:
        absent = c.get(job["links"]["zarr"] + "/no/such/key")
        assert absent.status_code == 404
        assert absent.headers["content-type"] == "application/problem+json"
        assert c.head(job["links"]["zarr"] + "/.zgroup").status_code == 404


def test_results_zip_streams_the_store_and_previews(live, finished):
    job, _arrays = finished
    with live.client() as c:
        r = c.get(job["links"]["zip"])
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/zip"
    archive = zipfile.ZipFile(io.BytesIO(r.content))
    assert archive.testzip() is None
    names = archive.namelist()
    assert "results.zarr/zarr.json" in names
    assert "previews/phase.png" in names
    root = next(iter((live.storage / "jobs").iterdir())) / "results.zarr"
    chunk = "results.zarr/object/c/0/0"
    assert archive.read(chunk) == (root / "object" / "c" / "0" / "0").read_bytes()


def test_previews(live, finished):
    job, _ = finished
    base = job["links"]["self"] + "/previews"
    with live.client() as c:
        png = c.get(f"{base}/phase.png")
        assert png.status_code == 200
        assert png.headers["content-type"] == "image/png"
        assert png.content.startswith(b"\x89PNG")
        assert c.get(f"{base}/probe.png").status_code == 404  # not written by this job
        assert c.get(f"{base}/nonsense.png").status_code == 404


def test_no_results_before_the_job_writes_them(live, tmp_path):
    with live.client() as c:
        job = submit(c, ready_dataset(c, tmp_path)["id"])
        r = c.get(job["links"]["self"] + "/results")
        assert r.status_code == 404
        assert "no results" in r.json()["detail"]
        assert c.get(job["links"]["self"] + "/results/zarr/zarr.json").status_code == 404
        assert c.get(job["links"]["self"] + "/results.zip").status_code == 404
