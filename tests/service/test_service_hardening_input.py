"""Hostile input at the edges of the API: integer headers, query bounds, JSON sizes, bodies."""

from __future__ import annotations

import hashlib
import socket

import pytest
from _service_testkit import OCTETS, TUS, declare, patch

from service.limits import MAX_JSON_BODY_BYTES, MAX_METADATA_BYTES, MAX_PAGE_OFFSET


def _problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    return r.json()


@pytest.mark.parametrize(
    "value",
    [
        "²".encode("latin-1"),  # str.isdigit() says yes, int() says no
        "١٢".encode(),  # Arabic-Indic digits: int() would take them
        b"12 3",
        b"+5",
        b"-1",
        b"0x10",
        b"1" * 20,  # more digits than any offset
        b"9223372036854775808",  # 2**63: no database column holds it
    ],
)
def test_upload_offset_takes_ascii_digits_only(live, value):
    with live.client() as c:
        url = declare(c, {"a.bin": b"x" * 10})["files"][0]["upload_url"]
        r = c.patch(
            url,
            content=b"x",
            headers={**TUS, "Content-Type": OCTETS, "Upload-Offset": value},
        )
        doc = _problem(r, 400)
        assert "Upload-Offset" in doc["detail"]
        assert r.headers["Tus-Resumable"] == "1.0.0"
        assert int(c.head(url, headers=TUS).headers["Upload-Offset"]) == 0


@pytest.mark.parametrize("value", ["²".encode("latin-1"), b"1" * 25, b"1 2"])
def test_upload_length_takes_ascii_digits_only(live, value):
    with live.client() as c:
        ds = declare(c, {"a.bin": b"x" * 10})
        r = c.post(
            "/v1/uploads",
            headers={
                **TUS,
                "Upload-Length": value,
                "Upload-Metadata": "dataset_id ZA==,filename YS5iaW4=",
            },
        )
        doc = _problem(r, 400)
        assert "Upload-Length" in doc["detail"]
        assert ds["id"]


@pytest.mark.parametrize("offset", [MAX_PAGE_OFFSET + 1, 2**63, 10**30])
def test_listing_offset_is_bounded_by_the_schema(live, offset):
    with live.client() as c:
        r = c.get("/v1/datasets", params={"offset": str(offset)})
        doc = _problem(r, 422)
        assert doc["errors"][0]["loc"] == ["query", "offset"]
        assert c.get("/v1/datasets", params={"offset": MAX_PAGE_OFFSET}).status_code == 200


def test_openapi_states_the_offset_bound(live):
    with live.client() as c:
        params = c.get("/openapi.json").json()["paths"]["/v1/datasets"]["get"]["parameters"]
    offset = next(p for p in params if p["name"] == "offset")
    assert offset["schema"]["maximum"] == MAX_PAGE_OFFSET


def test_large_metadata_is_refused_naming_it(live):
    body = {
        "name": "big",
        "files": [{"name": "a.bin", "size": 1, "sha256": hashlib.sha256(b"x").hexdigest()}],
        "metadata": {"notes": "n" * (MAX_METADATA_BYTES + 1)},
    }
    with live.client() as c:
        doc = _problem(c.post("/v1/datasets", json=body), 422)
        assert doc["errors"][0]["loc"] == ["body", "metadata"]
        assert str(MAX_METADATA_BYTES) in doc["detail"]
        assert c.get("/v1/datasets").json()["items"] == []
        body["metadata"] = {"notes": "n" * (MAX_METADATA_BYTES - 100)}
        assert c.post("/v1/datasets", json=body).status_code == 201


def _raw_request(url: str, head: bytes, body: bytes = b"") -> tuple[int, bytes]:
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        sock.sendall(head + body)
        data = b""
        while b"\r\n\r\n" not in data or not data.rstrip().endswith(b"}"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    return int(data.split(b" ", 2)[1]), data


def test_a_declared_oversized_json_body_is_refused_unread(live):
    head = (
        b"POST /v1/datasets HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        + f"Content-Length: {MAX_JSON_BODY_BYTES + 1}\r\n\r\n".encode()
    )
    status, data = _raw_request(live.url, head)  # nothing of the body is sent
    assert status == 413
    assert b"application/problem+json" in data
    assert b"x-request-id" in data.lower()


def test_a_chunked_oversized_json_body_is_refused(live):
    def body():
        for _ in range(MAX_JSON_BODY_BYTES // 65536 + 2):
            yield b" " * 65536

    with live.client() as c:
        r = c.post("/v1/datasets", content=body(), headers={"Content-Type": "application/json"})
        doc = _problem(r, 413)
        assert str(MAX_JSON_BODY_BYTES) in doc["detail"]


def test_a_chunked_small_json_body_still_works(live):
    payload = (
        b'{"name": "n", "files": [{"name": "a.bin", "size": 1, "sha256": "'
        + hashlib.sha256(b"x").hexdigest().encode()
        + b'"}]}'
    )

    def body():
        yield payload[:10]
        yield payload[10:]

    with live.client() as c:
        r = c.post("/v1/datasets", content=body(), headers={"Content-Type": "application/json"})
        assert r.status_code == 201, r.text


def test_tus_bodies_are_not_bounded_like_json(live):
    data = b"z" * (MAX_JSON_BODY_BYTES + 123_456)
    with live.client() as c:
        url = declare(c, {"a.bin": data})["files"][0]["upload_url"]
        r = patch(c, url, 0, data)
        assert r.status_code == 204, r.text
        assert int(r.headers["Upload-Offset"]) == len(data)


def test_a_body_that_is_not_utf8_is_a_validation_problem(live):
    with live.client() as c:
        r = c.post(
            "/v1/datasets",
            content=b'{"name": "\xff"}',
            headers={"Content-Type": "application/json"},
        )
        doc = _problem(r, 422)
        assert doc["errors"][0]["loc"] == ["body"]
        assert doc["errors"][0]["type"] == "json_invalid"
