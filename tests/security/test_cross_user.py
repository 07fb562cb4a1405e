"""Cross-user isolation over every route of the app, found from the app itself.

Alice uploads a dataset with tus, leaves a second upload half done, runs one job to results
and leaves another queued. Then every route and method the app declares is called with her
ids in its path as bob, with no token, and with alice's own revoked and expired tokens:
bob gets 404 for her things (never 403, and the same answer as for an id that does not
exist) and none of her data anywhere; the others get 401. Afterwards her records and files
are byte for byte what they were. A route that is neither public by design (listed below,
with the reason) nor reachable by these checks fails the test, so a new endpoint is covered.
"""

from __future__ import annotations

import base64
import hashlib
import io
import re
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from _postgres import PostgresServer, server_for_tests
from fastapi.routing import iter_route_contexts

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from _service_testkit import (
    OCTETS,
    TUS,
    LiveServer,
    checksum,
    datacube,
    declare,
    example_config,
    live_server,
    patch,
    run_as_worker,
    upload,
)

from service.app import create_app
from service.settings import Settings
from worker.store import JobStatus, TokenStatus

# (method, path as the app declares it) → why anyone may call it without a token.
PUBLIC: dict[tuple[str, str], str] = {
    ("GET", "/healthz"): "liveness probe for orchestrators; says only 'ok'",
    ("GET", "/readyz"): "readiness probe; reports the store and the disk, no user data",
    ("GET", "/metrics"): "Prometheus scrape of aggregate counters, no per-user data",
    ("GET", "/v1/service-info"): "version, limits and auth mode a client reads before signing in",
    ("GET", "/v1/config-schema"): "the JSON Schema of configs, the same for everyone",
    ("GET", "/openapi.json"): "the API description, the same for everyone",
    ("HEAD", "/openapi.json"): "the API description, the same for everyone",
    ("GET", "/docs"): "Swagger UI page (static; calls need a token)",
    ("HEAD", "/docs"): "Swagger UI page (static; calls need a token)",
    ("GET", "/docs/oauth2-redirect"): "Swagger UI helper page (static)",
    ("HEAD", "/docs/oauth2-redirect"): "Swagger UI helper page (static)",
    ("GET", "/redoc"): "ReDoc page (static; calls need a token)",
    ("HEAD", "/redoc"): "ReDoc page (static; calls need a token)",
    ("OPTIONS", "/v1/uploads"): "tus discovery: the protocol's OPTIONS carries no credentials",
    ("OPTIONS", "/v1/uploads/{upload_id}"): "tus discovery; the same headers for any id",
    ("GET", "/ui"): "a redirect to /ui/jobs, which asks for a token",
    ("GET", "/ui/login"): "the sign-in form; shows nothing of anyone's",
    ("POST", "/ui/login"): "exchanges an API token for a session cookie (same-origin only)",
    ("POST", "/ui/logout"): "ends the caller's own session (same-origin, CSRF token)",
    ("GET", "/ui/static/{name}"): "the pages' stylesheet and script",
}

# Collection routes where bob legitimately gets 2xx: his own (empty) lists.
BOBS_OWN_LISTS = {("GET", "/v1/datasets"), ("GET", "/v1/jobs"), ("GET", "/ui/jobs")}

_PARAM = re.compile(r"\{(\w+)(?::\w+)?\}")
_SECRET = "alice-secret-7d1f"  # in her dataset name, file names, labels and metadata


@dataclass
class Alice:
    """What alice owns, and the strings that must never reach anyone else."""

    values: dict[str, list[str]]  # path parameter → her ids (or keys) to put there
    ready_dataset: str
    pending_dataset: str
    pending_upload: str
    pending_offset: int
    pending_length: int
    pending_file: str
    done_job: str
    queued_job: str
    file_path: str
    config: dict[str, Any]
    markers: set[str] = field(default_factory=set)


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _alice_creates_everything(server: LiveServer, token: str) -> Alice:
    secret_file = f"{_SECRET}.npy"
    metadata = {"note": _SECRET}
    with server.client(token) as alice:
        ready = upload(alice, {secret_file: _npy(datacube((4, 4), k=64, seed=1))}, metadata)
        assert ready["status"] == "ready", ready["reason"]
        pending_bytes = _npy(datacube((2, 2), k=64, seed=2))
        pending = declare(alice, {f"{_SECRET}-2.npy": pending_bytes}, metadata, name=_SECRET)
        half = len(pending_bytes) // 2
        entry = pending["files"][0]
        r = patch(
            alice, entry["upload_url"], 0, pending_bytes[:half], checksum(pending_bytes[:half])
        )
        assert r.status_code == 204, r.text
        config = example_config()
        body = {"dataset_id": ready["id"], "config": config, "labels": {"sample": _SECRET}}
        done = alice.post("/v1/jobs", json=body)
        assert done.status_code == 201, done.text
        run_as_worker(server.store, done.json()["id"], server.storage)
        queued = alice.post("/v1/jobs", json=body)
        assert queued.status_code == 201, queued.text
        manifest = alice.get(f"/v1/jobs/{done.json()['id']}/results")
        assert manifest.status_code == 200, manifest.text
    ready_record = server.store.get_dataset(ready["id"])
    uploads = [u.id for u in server.store.list_uploads(ready["id"])]
    ids = {
        "dataset_id": [ready["id"], pending["id"]],
        "job_id": [done.json()["id"], queued.json()["id"]],
        "upload_id": [entry["upload_url"].rsplit("/", 1)[1], *uploads],
    }
    file_path = ready_record.files[0]["path"]
    every_id = [v for vs in ids.values() for v in vs]
    markers = {_SECRET, "alice", file_path, ready_record.files[0]["sha256"], *every_id}
    markers |= {_b64(v) for v in every_id}  # as tus Upload-Metadata carries them
    return Alice(
        values={**ids, "key": ["zarr.json"], "name": ["phase"]},
        ready_dataset=ready["id"],
        pending_dataset=pending["id"],
        pending_upload=ids["upload_id"][0],
        pending_offset=half,
        pending_length=len(pending_bytes),
        pending_file=entry["name"],
        done_job=ids["job_id"][0],
        queued_job=ids["job_id"][1],
        file_path=file_path,
        config=config,
        markers=markers,
    )


def _snapshot(server: LiveServer, alice: Alice) -> dict[str, Any]:
    """Alice's records in the store and every file under the storage folder (by content)."""
    store = server.store
    files = {}
    for path in sorted(server.storage.rglob("*")):
        if path.is_file() and not path.name.startswith("icgd.db"):
            files[str(path.relative_to(server.storage))] = hashlib.sha256(
                path.read_bytes()
            ).hexdigest()
    return {
        "datasets": store.list_datasets(limit=1000),
        "jobs": store.list_jobs(limit=1000),
        "uploads": [store.list_uploads(d) for d in (alice.ready_dataset, alice.pending_dataset)],
        "files": files,
    }


def _routes() -> Iterator[tuple[str, str]]:
    """(method, path format) of every HTTP route the app declares."""
    app = create_app(Settings(storage_dir=Path("icgd-data")))
    for context in iter_route_contexts(app.routes):
        methods, path = context.methods, context.path_format
        assert methods, f"route {context.name!r} declares no HTTP method: check it by hand"
        assert path, f"route {context.name!r} has no path: check it by hand"
        for method in sorted(methods):
            yield method, path


def _fill(path: str, values: dict[str, str]) -> str:
    def one(match: re.Match[str]) -> str:
        name = match.group(1)
        assert name in values, f"no value for path parameter {name!r} of {path}: add one"
        return values[name]

    return _PARAM.sub(one, path)


def _urls(path: str, alice: Alice) -> list[tuple[str, str, list[str]]]:
    """(url with alice's ids, the same url with ids that do not exist, the values put in)
    for every combination of her values."""
    names = _PARAM.findall(path)
    combos: list[dict[str, str]] = [{}]
    for name in names:
        assert name in alice.values, f"no value for path parameter {name!r} of {path}: add one"
        combos = [{**c, name: v} for c in combos for v in alice.values[name]]
    out = []
    for combo in combos:
        missing = {k: (str(uuid.uuid4()) if k.endswith("_id") else v) for k, v in combo.items()}
        values = [*combo.values(), *missing.values()]
        out.append((_fill(path, combo), _fill(path, missing), values))
    return out


def _variants(method: str, alice: Alice) -> list[dict[str, Any]]:
    """Requests aimed at alice's things: each a dict of httpx ``request`` arguments."""
    plain = {"headers": dict(TUS)}
    if method not in ("POST", "PATCH", "PUT"):
        return [plain]
    meta = ",".join(
        f"{k} {v}"
        for k, v in (
            ("dataset_id", _b64(alice.pending_dataset)),
            ("filename", _b64(alice.pending_file)),
        )
    )
    chunk = b"\0" * (alice.pending_length - alice.pending_offset)
    tus = {
        "headers": {
            **TUS,
            "Content-Type": OCTETS,
            "Upload-Offset": str(alice.pending_offset),
            "Upload-Length": str(alice.pending_length),
            "Upload-Metadata": meta,
        },
        "content": chunk,
        "refs": [alice.pending_dataset, alice.pending_file],  # in the metadata, encoded
    }
    bodies: list[dict[str, Any]] = [
        {"dataset_id": alice.ready_dataset, "config": alice.config, "labels": {}},
        {"name": "bob", "source": {"path": alice.file_path}},
        {},
    ]
    return [tus, *({"headers": dict(TUS), "json": b} for b in bodies)]


def _b64(text: str) -> str:
    return base64.b64encode(text.encode()).decode()


def _send(client: httpx.Client, method: str, url: str, **kwargs: Any) -> tuple[int, str, str]:
    """(status, content type, headers and body as text); a 2xx body is read only up to 64 KiB
    (an event stream only its first chunk)."""
    kwargs = {k: v for k, v in kwargs.items() if k != "refs"}
    with client.stream(method, url, **kwargs) as response:
        body = b""
        for part in response.iter_bytes():
            body += part
            if response.is_success and len(body) > 65536:
                break
            if response.is_success and url.endswith("/events"):
                break
        headers = "".join(
            f"{k}: {v}\n"
            for k, v in response.headers.items()
            if k not in ("date", "x-request-id", "content-length")
        )
        return (
            response.status_code,
            response.headers.get("content-type", ""),
            headers + "\n" + body.decode("utf-8", "replace"),
        )


def _leaks(text: str, alice: Alice, sent: str) -> set[str]:
    """Alice's markers in a response, apart from ids the request itself carried."""
    return {m for m in alice.markers if m in text and m not in sent}


def _same_shape(a: tuple[int, str, str], b: tuple[int, str, str], ids: list[str]) -> bool:
    """Whether two answers are the same but for the ids the requests carried."""

    def norm(text: str) -> str:
        text = re.sub(r'"request_id":"[^"]*"', '"request_id":"<each its own>"', text)
        for value in sorted(ids, key=len, reverse=True):
            text = text.replace(value, "<id>")
        return text

    return (a[0], a[1], norm(a[2])) == (b[0], b[1], norm(b[2]))


@pytest.fixture(scope="module")
def postgres() -> Iterator[PostgresServer]:
    with server_for_tests() as server:
        yield server


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database_url(request: pytest.FixtureRequest) -> Iterator[str | None]:
    """None (the SQLite file in the storage folder) or a new PostgreSQL database."""
    if request.param == "sqlite":
        yield None
        return
    server: PostgresServer = request.getfixturevalue("postgres")
    url = server.create_database()
    yield url
    server.drop_database(url)


@pytest.fixture
def scene(
    tmp_path: Path, database_url: str | None
) -> Iterator[tuple[LiveServer, dict[str, str], Alice]]:
    tokens = {"alice": "", "bob": ""}
    with live_server(
        tmp_path / "storage",
        tokens=tokens,
        database_url=database_url,
        events_poll_s=0.05,
        events_keepalive_s=0.5,
    ) as server:
        store = server.store
        tokens["alice-expired"] = store.create_token("alice", expires_in_s=0.5)
        tokens["alice-revoked"] = store.create_token("alice")
        with server.client(tokens["alice-revoked"]) as c:  # it worked before it was revoked
            assert c.get("/v1/jobs").status_code == 200
        store.revoke_token(store.token_id(tokens["alice-revoked"]))
        alice = _alice_creates_everything(server, tokens["alice"])
        while store.authenticate(tokens["alice-expired"]).status is not TokenStatus.EXPIRED:
            time.sleep(0.05)
        yield server, tokens, alice


def test_no_route_gives_alices_things_to_anyone_else(scene) -> None:
    server, tokens, alice = scene
    before = _snapshot(server, alice)
    routes = list(_routes())
    assert len(routes) >= 30, routes  # the enumeration found the app's routes
    checked: set[tuple[str, str]] = set()
    failures: list[str] = []

    def fail(what: str) -> None:
        failures.append(what)

    with (
        server.client() as anonymous,
        server.client(tokens["bob"]) as bob,
        server.client(tokens["alice-revoked"]) as revoked,
        server.client(tokens["alice-expired"]) as expired,
    ):
        for method, path in routes:
            route = (method, path)
            public = route in PUBLIC
            for url, missing_url, values in _urls(path, alice):
                variants = _variants(method, alice)
                for kwargs in variants:  # public routes: anyone, but nothing of alice's
                    if not public:
                        continue
                    status, _, text = _send(anonymous, method, url, **kwargs)
                    if leaked := _leaks(text, alice, url):
                        fail(f"{method} {url} (public) shows alice's {sorted(leaked)}")
                if public:
                    checked.add(route)
                    continue
                for name, client, why in (
                    ("no token", anonymous, "needs a bearer token"),
                    ("revoked token", revoked, "revoked"),
                    ("expired token", expired, "expired"),
                ):
                    for kwargs in variants:
                        status, _, text = _send(client, method, url, **kwargs)
                        if status != 401:
                            fail(f"{method} {url} with {name}: {status}, not 401")
                        elif method != "HEAD" and why not in text:
                            fail(f"{method} {url} with {name}: 401 does not say {why!r}")
                        if leaked := _leaks(text, alice, url):
                            fail(f"{method} {url} with {name} shows alice's {sorted(leaked)}")
                reached_owner_check = False
                for kwargs in variants:
                    sent = url + repr(kwargs.get("json")) + repr(kwargs.get("refs"))
                    answer = _send(bob, method, url, **kwargs)
                    status, _, text = answer
                    if leaked := _leaks(text, alice, sent):
                        fail(f"{method} {url} as bob shows alice's {sorted(leaked)}")
                    if route in BOBS_OWN_LISTS:
                        reached_owner_check = True
                        continue
                    if status < 400:
                        fail(f"{method} {url} as bob: {status}, not refused ({kwargs})")
                    if url == path:  # no ids in the path: refused on the body's references
                        reached_owner_check |= status in (403, 404)
                        continue
                    if status == 403:
                        fail(f"{method} {url} as bob: 403 tells him it exists; want 404")
                    reached_owner_check |= status == 404
                    other = _send(bob, method, missing_url, **kwargs)
                    if not _same_shape(answer, other, values):
                        fail(
                            f"{method} {url} as bob answers {answer[:2]} {answer[2][:120]!r} but "
                            f"{other[:2]} {other[2][:120]!r} for an id that does not exist"
                        )
                if not reached_owner_check:
                    fail(f"{method} {path}: no request as bob reached an ownership check")
                checked.add(route)

    unchecked = sorted(set(routes) - checked)
    assert not unchecked, f"routes neither public nor checked: {unchecked}"
    assert not failures, "\n".join(failures)

    assert _snapshot(server, alice) == before  # nothing of alice's changed, on disk or in store
    assert server.store.list_datasets(owner="bob") == []
    assert server.store.list_jobs(owner="bob") == []
    queued = server.store.get_job(alice.queued_job)
    assert (queued.status, queued.cancel_requested) == (JobStatus.QUEUED, False)
    with server.client(tokens["alice"]) as owner:  # and she still reaches all of it
        assert owner.get(f"/v1/jobs/{alice.done_job}/results").status_code == 200
        assert owner.get(f"/v1/jobs/{alice.done_job}/results/zarr/zarr.json").status_code == 200
        assert owner.get(f"/v1/datasets/{alice.pending_dataset}").status_code == 200
        r = owner.head(f"/v1/uploads/{alice.pending_upload}", headers=TUS)
        assert int(r.headers["Upload-Offset"]) == alice.pending_offset


def test_the_public_list_names_only_real_routes_or_documented_ones() -> None:
    declared = set(_routes())
    planned = {("GET", "/metrics")}  # DESIGN §6: public once it exists
    assert set(PUBLIC) - declared <= planned, sorted(set(PUBLIC) - declared - planned)
