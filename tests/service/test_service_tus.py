"""tus 1.0 uploads against a real server: chunks with checksums, interoperability with the
tuspy client, and every way a chunk can be refused without losing the bytes before it."""

from __future__ import annotations

import fcntl
import hashlib
import os
import socket
import threading
import time

import httpx
import numpy as np
import pytest
from _service_testkit import (
    OCTETS,
    TUS,
    checksum,
    declare,
    head_offset,
    live_server,
    patch,
    wait_dataset,
)


def _blob(n: int, seed: int = 0) -> bytes:
    return np.random.default_rng(seed).bytes(n)


def test_options_discovery(live):
    with live.client() as c:
        r = c.options("/v1/uploads")
    assert r.status_code == 204
    assert r.headers["Tus-Version"] == "1.0.0"
    assert set(r.headers["Tus-Extension"].split(",")) == {
        "creation",
        "creation-with-upload",
        "checksum",
        "termination",
        "expiration",
    }
    assert set(r.headers["Tus-Checksum-Algorithm"].split(",")) == {"sha256", "sha1"}
    assert int(r.headers["Tus-Max-Size"]) == live.settings.max_upload_bytes


@pytest.mark.parametrize("algorithm", ["sha256", "sha1"])
def test_upload_in_several_patches_with_checksums(live, algorithm):
    data = _blob(700_001)
    with live.client() as c:
        doc = declare(c, {"a.bin": data})
        assert doc["status"] == "uploading"
        url = doc["files"][0]["upload_url"]
        head = c.head(url, headers=TUS)
        assert head.headers["Upload-Length"] == str(len(data))
        assert head.headers["Upload-Offset"] == "0"
        assert "Upload-Expires" in head.headers
        assert head.headers["Cache-Control"] == "no-store"
        for offset in range(0, len(data), 250_000):
            part = data[offset : offset + 250_000]
            r = patch(c, url, offset, part, checksum(part, algorithm))
            assert r.status_code == 204, r.text
            assert r.headers["Upload-Offset"] == str(offset + len(part))
            assert r.headers["Tus-Resumable"] == "1.0.0"
        final = wait_dataset(c, doc["id"])
    # not a dataset format: the bytes verified, then the probe names the problem
    assert final["status"] == "invalid"
    assert "cannot tell the format" in final["reason"]
    assert final["files"][0]["complete"] is True
    stored = list((live.storage / "datasets").rglob("a.bin"))
    assert len(stored) == 1
    assert stored[0].read_bytes() == data
    assert not list((live.storage / "uploads").iterdir())


def test_checksum_mismatch_is_460_and_keeps_the_offset(live):
    data = _blob(300_000)
    with live.client() as c:
        url = declare(c, {"a.bin": data})["files"][0]["upload_url"]
        assert patch(c, url, 0, data[:100_000], checksum(data[:100_000])).status_code == 204
        bad = patch(c, url, 100_000, data[100_000:200_000], checksum(b"something else"))
        assert bad.status_code == 460
        assert bad.headers["content-type"] == "application/problem+json"
        assert "100000" in bad.json()["detail"]
        assert head_offset(c, url) == 100_000
        part = next((live.storage / "uploads").iterdir())
        assert part.stat().st_size == 100_000  # the refused chunk's bytes are gone
        good = patch(c, url, 100_000, data[100_000:], checksum(data[100_000:]))
        assert good.status_code == 204


def test_wrong_offset_is_409(live):
    data = _blob(1000)
    with live.client() as c:
        url = declare(c, {"a.bin": data})["files"][0]["upload_url"]
        assert patch(c, url, 0, data[:500]).status_code == 204
        for offset in (0, 400, 600):
            r = patch(c, url, offset, data[offset:])
            assert r.status_code == 409, offset
            assert r.headers["Upload-Offset"] == "500"
        assert head_offset(c, url) == 500


def test_more_bytes_than_declared_is_413(live):
    data = _blob(1000)
    with live.client() as c:
        url = declare(c, {"a.bin": data})["files"][0]["upload_url"]
        assert patch(c, url, 0, data[:600]).status_code == 204
        r = patch(c, url, 600, data[600:] + b"extra")  # Content-Length says too much
        assert r.status_code == 413
        assert "Upload-Length 1000" in r.json()["detail"]

        def chunked():  # no Content-Length: found out while streaming
            yield data[600:]
            yield b"extra"

        r = patch(c, url, 600, chunked())
        assert r.status_code == 413
        assert head_offset(c, url) == 600
        part = next((live.storage / "uploads").iterdir())
        assert part.stat().st_size == 600


def test_missing_tus_header_wrong_content_type_and_bad_checksum_header(live):
    data = _blob(100)
    with live.client() as c:
        url = declare(c, {"a.bin": data})["files"][0]["upload_url"]
        r = c.patch(url, content=data, headers={"Content-Type": OCTETS, "Upload-Offset": "0"})
        assert r.status_code == 412
        assert r.headers["Tus-Version"] == "1.0.0"
        r = c.patch(
            url,
            content=data,
            headers={**TUS, "Upload-Offset": "0", "Content-Type": "application/json"},
        )
        assert r.status_code == 415
        r = patch(c, url, 0, data, "md5 AAAA")
        assert r.status_code == 400
        assert "md5" in r.json()["detail"]
        r = patch(c, url, 0, data, **{"Upload-Offset": "-3"})
        assert r.status_code == 400
        assert head_offset(c, url) == 0


def test_whole_file_sha256_mismatch_makes_the_dataset_invalid(live):
    data = _blob(5000)
    with live.client() as c:
        body = {
            "name": "x",
            "files": [
                {"name": "a.bin", "size": len(data), "sha256": hashlib.sha256(b"other").hexdigest()}
            ],
        }
        doc = c.post("/v1/datasets", json=body).json()
        url = doc["files"][0]["upload_url"]
        assert patch(c, url, 0, data, checksum(data)).status_code == 204
        final = wait_dataset(c, doc["id"])
    assert final["status"] == "invalid"
    assert hashlib.sha256(data).hexdigest() in final["reason"]
    assert "upload it again" in final["reason"]


def _raw_partial_patch(
    url: str, offset: int, length: int, sent: bytes, extra: dict[str, str] | None = None
) -> None:
    """Send a PATCH announcing ``length`` bytes, send only ``sent``, then hang up."""
    u = httpx.URL(url)
    headers = {
        **TUS,
        "Content-Type": OCTETS,
        "Upload-Offset": str(offset),
        "Content-Length": str(length),
        **(extra or {}),
    }
    head = f"PATCH {u.raw_path.decode()} HTTP/1.1\r\nHost: {u.host}:{u.port}\r\n" + "".join(
        f"{k}: {v}\r\n" for k, v in headers.items()
    )
    with socket.create_connection((u.host, u.port)) as s:
        s.sendall(head.encode() + b"\r\n" + sent)
        time.sleep(0.3)


def _writer_holds(part) -> bool:
    """Whether a request holds the part file's writer lock (the server's flock)."""
    fd = os.open(part, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # closing drops our lock, if we got it
    return False


def _until(what: str, predicate, timeout_s: float = 120.0) -> None:
    """Poll ``predicate``; ``timeout_s`` is a hang guard, not a timing assertion."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_client_disconnect_keeps_the_bytes_received(live):
    data = _blob(2_000_000)
    with live.client() as c:
        doc = declare(c, {"a.bin": data})
        url = doc["files"][0]["upload_url"]
        _raw_partial_patch(url, 0, len(data), data[:1_234_567])
        part = next((live.storage / "uploads").iterdir())
        _until("the cut-off request to end", lambda: not _writer_holds(part))
        _until("the offset to move", lambda: head_offset(c, url) != 0)
        offset = head_offset(c, url)
        assert offset == 1_234_567  # all that arrived, durably, and nothing more
        assert part.read_bytes() == data[:offset]
        # with a checksum, an unfinished chunk cannot be verified: nothing is kept
        _raw_partial_patch(
            url,
            offset,
            len(data) - offset,
            data[offset : offset + 1000],
            {"Upload-Checksum": checksum(data[offset:])},
        )
        _until("the cut-off request to end", lambda: not _writer_holds(part))
        assert head_offset(c, url) == offset
        # as a client would: while the server still winds the cut-off request down it
        # answers 409 (another request is writing); then the offset is unchanged
        answers = []
        _until(
            "the upload to take the rest",
            lambda: answers.append(patch(c, url, offset, data[offset:], checksum(data[offset:])))
            or answers[-1].status_code != 409,
        )
        assert answers[-1].status_code == 204, answers[-1].text
        assert wait_dataset(c, doc["id"])["files"][0]["complete"]
    stored = next((live.storage / "datasets").rglob("a.bin"))
    assert hashlib.sha256(stored.read_bytes()).hexdigest() == hashlib.sha256(data).hexdigest()


def test_concurrent_patches_cannot_both_win(live):
    data = _blob(400_000)
    with live.client() as c:
        url = declare(c, {"a.bin": data})["files"][0]["upload_url"]
        started, release = threading.Event(), threading.Event()

        def slow():
            yield data[:100_000]
            started.set()
            assert release.wait(120)  # held open until the second PATCH has its answer
            yield data[100_000:200_000]

        results = {}

        def first():
            with httpx.Client(timeout=30) as c1:
                results["first"] = patch(c1, url, 0, slow()).status_code

        t = threading.Thread(target=first)
        t.start()
        assert started.wait(120)
        part = next((live.storage / "uploads").iterdir())
        _until("the first PATCH to hold the upload", lambda: _writer_holds(part))
        second = patch(c, url, 0, data[:50_000])
        release.set()
        t.join()
        assert results["first"] == 204
        assert second.status_code == 409
        assert head_offset(c, url) == 200_000
        part = next((live.storage / "uploads").iterdir())
        assert part.read_bytes() == data[:200_000]


def test_tuspy_client_uploads_a_file_that_verifies(live, tmp_path):
    from tusclient import client as tus_client

    data = _blob(1_300_000, seed=3)
    src = tmp_path / "scan.bin"
    src.write_bytes(data)
    with live.client() as c:
        # 1) into the upload URL that POST /v1/datasets returned
        doc = declare(c, {"scan.bin": data})
        tus = tus_client.TusClient(live.url + "/v1/uploads")
        with open(src, "rb") as fh:
            tus.uploader(
                file_stream=fh,
                url=doc["files"][0]["upload_url"],
                chunk_size=400_000,
                upload_checksum=True,
            ).upload()
        first = wait_dataset(c, doc["id"])
        # 2) with tus creation: the client creates the upload itself from metadata
        doc2 = declare(c, {"scan.bin": data}, name="second")
        with open(src, "rb") as fh:
            tus.uploader(
                file_stream=fh,
                chunk_size=500_000,
                upload_checksum=True,
                metadata={"dataset_id": doc2["id"], "filename": "scan.bin"},
            ).upload()
        second = wait_dataset(c, doc2["id"])
    for final in (first, second):
        assert final["files"][0]["complete"], final
        assert "cannot tell the format" in final["reason"]  # verified; not a dataset format
    stored = sorted((live.storage / "datasets").rglob("scan.bin"))
    assert len(stored) == 2
    assert all(p.read_bytes() == data for p in stored)


def test_creation_with_upload_and_termination(live):
    data = _blob(10_000)
    with live.client() as c:
        doc = declare(c, {"a.bin": data})
        meta = f"dataset_id {_b64s(doc['id'])},filename {_b64s('a.bin')}"
        r = c.post(
            "/v1/uploads",
            content=data[:4000],
            headers={
                **TUS,
                "Upload-Length": str(len(data)),
                "Upload-Metadata": meta,
                "Content-Type": OCTETS,
                "Upload-Checksum": checksum(data[:4000]),
            },
        )
        assert r.status_code == 201, r.text
        url = r.headers["Location"]
        assert r.headers["Upload-Offset"] == "4000"
        assert url != doc["files"][0]["upload_url"]
        old = c.head(doc["files"][0]["upload_url"], headers=TUS)
        assert old.status_code == 404  # the restarted upload replaced the declared one
        assert c.delete(url, headers=TUS).status_code == 204
        assert c.head(url, headers=TUS).status_code == 404
        assert not list((live.storage / "uploads").iterdir())
        wrong = c.post(
            "/v1/uploads", headers={**TUS, "Upload-Length": "5", "Upload-Metadata": meta}
        )
        assert wrong.status_code == 400
        assert "10000" in wrong.json()["detail"]


def _b64s(text: str) -> str:
    import base64

    return base64.b64encode(text.encode()).decode()


def test_unfinished_uploads_expire(tmp_path):
    data = _blob(1000)
    with (
        live_server(tmp_path / "s", upload_expiry_s=0.5, expiry_sweep_s=0.1) as server,
        server.client() as c,
    ):
        url = declare(c, {"a.bin": data})["files"][0]["upload_url"]
        assert patch(c, url, 0, data[:10]).status_code == 204
        r = c.head(url, headers=TUS)
        assert r.status_code == 200
        expires = r.headers["Upload-Expires"]
        assert expires.endswith("GMT")
        deadline = time.monotonic() + 10
        while c.head(url, headers=TUS).status_code != 404:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert not list((server.storage / "uploads").iterdir())


def test_names_are_validated(live):
    with live.client() as c:
        for bad in ("../x.h5", "a/b.h5", ".hidden", "x\\y", ""):
            body = {"name": "n", "files": [{"name": bad, "size": 1, "sha256": "0" * 64}]}
            r = c.post("/v1/datasets", json=body)
            assert r.status_code == 422, bad
            assert r.json()["errors"][0]["loc"][:4] == ["body", "files", 0, "name"], bad
        r = c.post(
            "/v1/datasets",
            json={
                "name": "n",
                "files": [
                    {"name": "a.h5", "size": 1, "sha256": "0" * 64},
                    {"name": "a.h5", "size": 2, "sha256": "0" * 64},
                ],
            },
        )
        assert r.status_code == 422
        assert "twice" in r.json()["detail"]


def test_too_large_file_is_refused_at_declaration(tmp_path):
    with live_server(tmp_path / "s", max_upload_bytes=1000) as server, server.client() as c:
        r = c.post(
            "/v1/datasets",
            json={"name": "n", "files": [{"name": "a.h5", "size": 1001, "sha256": "0" * 64}]},
        )
    assert r.status_code == 413
    assert "files.0.size" in r.json()["detail"]
