"""Health, readiness, service info, the config schema, the committed OpenAPI document and the
one problem-document shape of every error."""

from __future__ import annotations

import json
from pathlib import Path

from service.app import openapi_json

ROOT = Path(__file__).resolve().parents[2]


def test_health_ready_and_info(live):
    with live.client() as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        assert c.get("/readyz").json() == {"status": "ready"}
        info = c.get("/v1/service-info").json()
        assert info["tus"]["version"] == "1.0.0"
        assert "checksum" in info["tus"]["extensions"]
        assert info["limits"]["max_upload_bytes"] == live.settings.max_upload_bytes
        schema = c.get(info["links"]["config_schema"]).json()
        assert "experiment" in schema["properties"]
        assert schema["additionalProperties"] is False
        assert c.get(info["links"]["openapi"]).json()["info"]["title"] == "icgd"


def test_readyz_fails_when_the_storage_is_gone(live):
    moved = live.storage.with_name("moved")
    live.storage.rename(moved)
    live.storage.write_text("not a folder")  # e.g. an unmounted volume
    try:
        with live.client() as c:
            r = c.get("/readyz")
            assert c.get("/healthz").status_code == 200
    finally:
        live.storage.unlink()
        moved.rename(live.storage)
    assert r.status_code == 503
    assert "not writable" in r.json()["detail"]


def test_every_error_is_a_problem_document(live):
    with live.client() as c:
        cases = [
            c.get("/no/such/route"),
            c.put("/v1/jobs"),
            c.post("/v1/jobs", json={"dataset_id": 3}),
            c.post(
                "/v1/datasets", content=b"{not json", headers={"Content-Type": "application/json"}
            ),
            c.get("/v1/datasets/unknown"),
        ]
    for r in cases:
        assert r.headers["content-type"] == "application/problem+json", r.request.url
        body = r.json()
        assert set(body) >= {"type", "title", "status", "detail"}
        assert body["status"] == r.status_code
    assert [r.status_code for r in cases] == [404, 405, 422, 422, 404]
    locs = [e["loc"] for e in cases[2].json()["errors"]]
    assert ["body", "dataset_id"] in locs
    assert ["body", "config"] in locs


def test_committed_openapi_is_current():
    committed = (ROOT / "openapi" / "openapi.json").read_text(encoding="utf-8")
    assert committed == openapi_json(), (
        "openapi/openapi.json is stale: run 'icgd openapi --out openapi/openapi.json'"
    )
    document = json.loads(committed)
    assert "/v1/uploads/{upload_id}" in document["paths"]
    assert "ReconstructionConfig" in document["components"]["schemas"]
