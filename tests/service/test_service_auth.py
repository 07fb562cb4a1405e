"""Authentication and ownership against a real server: bearer tokens, 404 for what belongs
to another user, and the open mode only on loopback."""

from __future__ import annotations

import hashlib
import subprocess
import time
from pathlib import Path

import pytest
from _serve import icgd_command
from _service_testkit import TUS, declare, live_server, patch, ready_dataset, run_as_worker, submit

from service.app import OpenModeRefused, create_app
from service.settings import Settings, is_loopback


def test_requests_without_or_with_a_bad_token_are_401(authed):
    for headers in ({}, {"Authorization": "Bearer icgd_nope"}, {"Authorization": "Basic x"}):
        with authed.client() as c:
            r = c.get("/v1/jobs", headers=headers)
        assert r.status_code == 401, headers
        assert r.headers["WWW-Authenticate"].startswith("Bearer")
        assert r.headers["content-type"] == "application/problem+json"
        assert "icgd token create" in r.json()["detail"]


def test_another_users_things_do_not_exist(authed, tokens, tmp_path):
    with authed.client(tokens["alice"]) as alice:
        dataset = ready_dataset(alice, tmp_path)
        pending = declare(alice, {"b.bin": b"0123456789"})
        job = submit(alice, dataset["id"])
        run_as_worker(authed.store, job["id"], authed.storage)
        job = alice.get(job["links"]["self"]).json()
    links = job["links"]
    upload_url = pending["files"][0]["upload_url"]
    with authed.client(tokens["bob"]) as bob:
        for method, url in [
            ("GET", f"/v1/datasets/{dataset['id']}"),
            ("DELETE", f"/v1/datasets/{dataset['id']}"),
            ("GET", links["self"]),
            ("DELETE", links["self"]),
            ("POST", links["cancel"]),
            ("GET", links["events"]),
            ("GET", links["results"]),
            ("GET", links["zarr"] + "/zarr.json"),
            ("HEAD", links["zarr"] + "/zarr.json"),
            ("GET", links["zip"]),
            ("GET", links["self"] + "/previews/phase.png"),
        ]:
            r = bob.request(method, url)
            assert r.status_code == 404, (method, url)
        assert bob.head(upload_url, headers=TUS).status_code == 404
        assert patch(bob, upload_url, 0, b"0123456789").status_code == 404
        r = bob.post("/v1/jobs", json={"dataset_id": dataset["id"], "config": {}})
        assert r.status_code in (404, 422)
        r = bob.post("/v1/jobs", json={"dataset_id": dataset["id"], "config": job["config"]})
        assert r.status_code == 404
        assert bob.get("/v1/jobs").json()["total"] == 0
        assert bob.get("/v1/datasets").json()["items"] == []
    with authed.client(tokens["alice"]) as alice:  # and alice still has all of it
        assert alice.get(links["results"]).status_code == 200
        assert alice.head(upload_url, headers=TUS).status_code == 200
        assert alice.get("/v1/jobs").json()["total"] == 1


def test_open_mode_ends_once_a_token_exists(live):
    with live.client() as c:
        assert c.get("/v1/jobs").status_code == 200
        assert c.get("/v1/service-info").json()["auth"] == "open"
        token = live.store.create_token("carol")
        assert c.get("/v1/jobs").status_code == 401
        assert c.get("/v1/jobs", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        assert c.get("/v1/service-info").json()["auth"] == "bearer"


@pytest.mark.anyio
async def test_refuses_to_start_open_on_a_public_address(tmp_path):
    app = create_app(Settings(storage_dir=tmp_path, host="0.0.0.0"))
    with pytest.raises(OpenModeRefused, match="icgd token create"):
        async with app.router.lifespan_context(app):
            pass


@pytest.mark.anyio
async def test_starts_on_a_public_address_once_a_token_exists(tmp_path):
    from worker.store import open_store

    settings = Settings(storage_dir=tmp_path, host="0.0.0.0")
    with open_store(settings.store_url) as store:
        store.create_token("alice")
    app = create_app(settings)
    async with app.router.lifespan_context(app):
        assert app.state.service.settings.host == "0.0.0.0"


def test_loopback_addresses():
    assert all(is_loopback(h) for h in ("127.0.0.1", "127.1.2.3", "::1", "[::1]", "localhost"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "10.0.0.1", "example", ""))


def _token_create(storage: Path, user: str) -> subprocess.CompletedProcess[str]:
    """``icgd token create --user USER --storage STORAGE`` in a subprocess."""
    return subprocess.run(
        icgd_command("token", "create", "--user", user, "--storage", str(storage)),
        capture_output=True,
        text=True,
    )


def test_token_cli_prints_a_working_token(tmp_path):
    storage = tmp_path / "storage"
    with live_server(storage, tokens={}) as server:
        out = _token_create(storage, "dave")
        assert out.returncode == 0, out.stderr
        token = out.stdout.strip()
        assert token
        assert "\n" not in token
        assert "shown only this once" in out.stderr
        with server.client(token) as c:
            assert c.get("/v1/jobs").status_code == 200
        assert server.store.user_for_token(token) == "dave"
    bad = _token_create(storage, "a b")
    assert bad.returncode == 2
    assert "--user" in bad.stderr


def _token_cli(storage: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """``icgd token ARGS --storage STORAGE`` in a subprocess."""
    return subprocess.run(
        icgd_command("token", *args, "--storage", str(storage)), capture_output=True, text=True
    )


def test_a_revoked_token_is_refused_on_the_next_request(authed, tokens):
    with authed.client(tokens["alice"]) as alice:
        assert alice.get("/v1/jobs").status_code == 200
        authed.store.revoke_token(authed.store.token_id(tokens["alice"]))
        r = alice.get("/v1/jobs")
    assert r.status_code == 401
    assert r.headers["WWW-Authenticate"].startswith("Bearer")
    detail = r.json()["detail"]
    assert "revoked" in detail
    assert authed.store.token_id(tokens["alice"]) in detail
    assert "icgd token create" in detail
    with authed.client(tokens["bob"]) as bob:  # other tokens are untouched
        assert bob.get("/v1/jobs").status_code == 200


def test_an_expired_token_is_refused_saying_so(authed):
    token = authed.store.create_token("carol", expires_in_s=5.0)  # a loaded machine's margin
    with authed.client(token) as carol:
        assert carol.get("/v1/jobs").status_code == 200
        deadline = time.monotonic() + 60  # a hang guard: wait for the expiry, not a set time
        while authed.store.user_for_token(token) is not None:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        r = carol.get("/v1/jobs")
    assert r.status_code == 401
    detail = r.json()["detail"]
    assert "expired on" in detail
    assert "icgd token create --user NAME [--expires-in DAYS]" in detail


def test_requests_record_the_last_use_about_once_a_minute(authed, tokens):
    token_id = authed.store.token_id(tokens["alice"])

    def last_used():
        return next(t.last_used for t in authed.store.list_tokens() if t.id == token_id)

    assert last_used() is None
    with authed.client(tokens["alice"]) as alice:
        assert alice.get("/v1/jobs").status_code == 200
        first = last_used()
        assert first is not None
        for _ in range(3):
            assert alice.get("/v1/jobs").status_code == 200
    assert last_used() == first  # later requests within the minute write nothing
    assert next(t for t in authed.store.list_tokens() if t.user == "bob").last_used is None


def test_revoking_every_token_does_not_reopen_a_loopback_server(live):
    with live.client() as c:
        assert c.get("/v1/jobs").status_code == 200  # open: no token yet
        token = live.store.create_token("carol")
        live.store.revoke_token(live.store.token_id(token))
        r = c.get("/v1/jobs")
        assert r.status_code == 401
        assert "needs a bearer token" in r.json()["detail"]
        assert c.get("/v1/service-info").json()["auth"] == "bearer"


def test_token_cli_lists_revokes_and_expires(tmp_path):
    storage = tmp_path / "storage"
    with live_server(storage, tokens={}) as server:
        made = _token_cli(storage, "create", "--user", "erin", "--expires-in", "2")
        assert made.returncode == 0, made.stderr
        token = made.stdout.strip()
        token_id = server.store.token_id(token)
        assert token_id in made.stderr
        assert "expires" in made.stderr
        with server.client(token) as c:
            assert c.get("/v1/jobs").status_code == 200
        listed = _token_cli(storage, "list")
        assert listed.returncode == 0, listed.stderr
        header, row = listed.stdout.splitlines()
        assert header.split() == ["ID", "USER", "CREATED", "EXPIRES", "LAST", "USED", "STATUS"]
        cells = row.split()
        assert (cells[0], cells[1], cells[-1]) == (token_id, "erin", "live")
        assert "never" not in row  # it expires and was used
        info = server.store.list_tokens()[0]
        assert abs((info.expires - info.created).total_seconds() - 2 * 86400) < 1
        assert token not in listed.stdout + listed.stderr
        assert hashlib.sha256(token.encode()).hexdigest() not in listed.stdout
        revoked = _token_cli(storage, "revoke", token_id)
        assert revoked.returncode == 0, revoked.stderr
        assert "revoked" in revoked.stdout
        with server.client(token) as c:
            assert c.get("/v1/jobs").status_code == 401
        assert "revoked" in _token_cli(storage, "list", "--user", "erin").stdout
        again = _token_cli(storage, "revoke", token_id)
        assert (again.returncode, "already revoked" in again.stdout) == (0, True)
    unknown = _token_cli(storage, "revoke", "000000000000")
    assert unknown.returncode == 2
    assert "icgd token list" in unknown.stderr
    bad = _token_cli(storage, "create", "--user", "erin", "--expires-in", "0")
    assert bad.returncode == 2
    assert "--expires-in" in bad.stderr
