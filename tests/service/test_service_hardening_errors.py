"""Responses carry no server internals (paths, exception names, tracebacks), every response
has a request id that the problem documents and the log records name, and the OpenAPI
document tells the truth about error bodies and the tus headers."""

from __future__ import annotations

import asyncio
import errno
import json
import logging
import re

import httpx
import pytest
from _service_testkit import TUS, datacube, declare, h5_bytes, patch, upload

from service.app import create_app
from service.settings import Settings

_HEX_ID = re.compile(r"[0-9a-f]{32}")


def test_every_response_has_a_request_id(live):
    with live.client() as c:
        ok = c.get("/healthz")
        assert _HEX_ID.fullmatch(ok.headers["X-Request-ID"])
        other = c.get("/healthz")
        assert other.headers["X-Request-ID"] != ok.headers["X-Request-ID"]
        r = c.get("/v1/datasets/nope", headers={"X-Request-ID": "client-42.a_b"})
        assert r.status_code == 404
        assert r.headers["X-Request-ID"] == "client-42.a_b"
        assert r.json()["request_id"] == "client-42.a_b"


@pytest.mark.parametrize("offered", ["has space", "x" * 65, "../etc", "-leading", "é"])
def test_an_unsafe_client_request_id_is_replaced(live, offered):
    with live.client() as c:
        r = c.get("/v1/datasets/nope", headers={"X-Request-ID": offered.encode()})
    assert r.status_code == 404
    assert _HEX_ID.fullmatch(r.headers["X-Request-ID"])
    assert r.json()["request_id"] == r.headers["X-Request-ID"]


def test_a_validation_problem_names_the_request(live):
    with live.client() as c:
        r = c.post("/v1/datasets", json={"name": ""}, headers={"X-Request-ID": "req-1"})
    assert r.status_code == 422
    assert r.json()["request_id"] == "req-1"
    assert r.headers["X-Request-ID"] == "req-1"


def _get_from_failing_route(tmp_path, headers: dict) -> httpx.Response:
    """GET a route (added to a new app) that logs a line and raises with a server path."""
    app = create_app(Settings(storage_dir=tmp_path / "storage"))

    async def boom() -> dict:
        logging.getLogger("icgd.service").warning("about to fail")
        raise RuntimeError(f"cannot open {tmp_path}/secret.db")

    app.add_api_route("/boom", boom)

    async def get() -> httpx.Response:
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
            return await c.get("/boom", headers=headers)

    return asyncio.run(get())


def test_an_unexpected_error_answers_only_the_request_id(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="icgd.service")
    r = _get_from_failing_route(tmp_path, {"X-Request-ID": "trace-me"})
    assert r.status_code == 500
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.headers["X-Request-ID"] == "trace-me"
    doc = r.json()
    assert doc["request_id"] == "trace-me"
    assert "trace-me" in doc["detail"]
    for leak in ("RuntimeError", "secret", str(tmp_path), "Traceback"):
        assert leak not in r.text
    records = [rec for rec in caplog.records if rec.name == "icgd.service"]
    assert {rec.getMessage() for rec in records} >= {"about to fail"}
    assert all(getattr(rec, "request_id", None) == "trace-me" for rec in records)
    failure = next(rec for rec in records if rec.exc_info)
    assert "secret.db" in str(failure.exc_info[1])  # the details are in the log


def test_dataset_documents_carry_no_server_paths(live, tmp_path):
    with live.client() as c:
        doc = upload(c, {"scan.h5": h5_bytes(tmp_path, datacube())})
        assert doc["status"] == "ready", doc["reason"]
        assert doc["info"]["path"] == "scan.h5"
        listed = c.get("/v1/datasets").text
    for text in (json.dumps(doc), listed):
        assert str(live.storage) not in text
        assert str(live.storage.resolve()) not in text


def test_a_failed_verification_names_no_exception(live, monkeypatch):
    import service.state

    def broken(*args, **kwargs):
        raise RuntimeError("/srv/icgd/datasets/abc: database is locked")

    monkeypatch.setattr(service.state, "finalize_dataset", broken)
    with live.client() as c:
        doc = upload(c, {"a.bin": b"0123456789"})
    assert doc["status"] == "invalid"
    assert "RuntimeError" not in doc["reason"]
    assert "/srv" not in doc["reason"]
    assert "server failed while verifying" in doc["reason"]


def test_a_failed_write_names_no_server_path(live, monkeypatch):
    import service.upload_chunks

    def failing_write(self, blocks):
        raise OSError(errno.EIO, "Input/output error", "/srv/icgd/uploads/secret.part")

    monkeypatch.setattr(service.upload_chunks._Part, "write", failing_write)
    with live.client() as c:
        url = declare(c, {"a.bin": b"0123456789"})["files"][0]["upload_url"]
        r = patch(c, url, 0, b"0123456789")
        assert r.status_code == 500
        detail = r.json()["detail"]
        assert "secret.part" not in detail
        assert "Input/output" not in detail
        assert "nothing of the chunk at offset 0 was kept" in detail
        assert r.json()["request_id"] == r.headers["X-Request-ID"]
        assert c.head(url, headers=TUS).headers["Upload-Offset"] == "0"


def test_readiness_names_no_server_path(live):
    moved = live.storage.with_name("moved")
    live.storage.rename(moved)
    live.storage.write_text("not a folder")
    try:
        with live.client() as c:
            r = c.get("/readyz")
    finally:
        live.storage.unlink()
        moved.rename(live.storage)
    assert r.status_code == 503
    assert str(live.storage) not in r.text
    assert "Errno" not in r.text


# -- OpenAPI -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def openapi() -> dict:
    return create_app(Settings(storage_dir="icgd-data")).openapi()


def test_openapi_error_responses_are_problem_documents(openapi):
    seen = 0
    for path, item in openapi["paths"].items():
        for method, op in item.items():
            for code, response in op["responses"].items():
                if code[0] not in "45" and code != "default":
                    continue
                seen += 1
                content = response.get("content", {})
                assert list(content) == ["application/problem+json"], (path, method, code)
                schema = content["application/problem+json"]["schema"]
                assert schema == {"$ref": "#/components/schemas/ProblemDocument"}
    assert seen > 20
    schemas = openapi["components"]["schemas"]
    assert "request_id" in schemas["ProblemDocument"]["properties"]
    assert "HTTPValidationError" not in schemas
    assert "422" in openapi["paths"]["/v1/datasets"]["post"]["responses"]


@pytest.mark.parametrize(
    ("method", "path", "success"),
    [
        ("post", "/v1/uploads", "201"),
        ("head", "/v1/uploads/{upload_id}", "200"),
        ("patch", "/v1/uploads/{upload_id}", "204"),
        ("delete", "/v1/uploads/{upload_id}", "204"),
    ],
)
def test_openapi_declares_the_tus_resumable_header(openapi, method, path, success):
    op = openapi["paths"][path][method]
    param = next(p for p in op["parameters"] if p["name"] == "Tus-Resumable")
    assert param["in"] == "header"
    assert param["required"] is True
    assert param["schema"]["enum"] == ["1.0.0"]
    assert "Tus-Resumable" in op["responses"][success]["headers"]
    if method in ("head", "patch"):
        assert "Upload-Offset" in op["responses"][success]["headers"]
