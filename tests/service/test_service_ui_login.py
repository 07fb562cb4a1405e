"""Browser sign-in of the job pages against a real server: an API token is exchanged for a
signed, HttpOnly, SameSite=Strict session cookie that works on ``/ui`` only, ends with its
token (revoked or expired) or on sign-out (a copy of it too, across restarts), and every POST
of the pages is same-origin and carries the session's CSRF token."""

from __future__ import annotations

import base64
import json
import re
import sqlite3
import stat
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
from _service_testkit import LiveServer, live_server, ready_dataset, run_as_worker, submit

from service.sessions import COOKIE, ENDED_FILE, KEY_FILE, SessionKeeper
from worker.store import JobStatus, TokenStatus

_CSRF = re.compile(r'name="csrf" value="([^"]+)"')


def _browser(server: LiveServer, **kwargs) -> httpx.Client:
    """A client that behaves like a browser on the pages: no bearer header, its own cookies."""
    return httpx.Client(base_url=server.url, timeout=30.0, **kwargs)


def _sign_in(
    server: LiveServer, client: httpx.Client, token: str, next_path: str = "/ui/jobs"
) -> httpx.Response:
    return client.post(
        "/ui/login",
        data={"token": token, "next": next_path},
        headers={"Origin": server.url},
    )


@contextmanager
def _signed_in(server: LiveServer, token: str) -> Iterator[httpx.Client]:
    """A browser-like client signed in with ``token``."""
    with _browser(server) as client:
        response = _sign_in(server, client, token)
        assert response.status_code == 303, response.text
        assert client.cookies.get(COOKIE)
        yield client


def _cookie_header(value: str) -> dict[str, str]:
    return {"Cookie": f"{COOKIE}={value}"}


def _set_cookie(response: httpx.Response) -> dict[str, str]:
    """The attributes of the session cookie a response sets (names lower-cased)."""
    header = next(h for h in response.headers.get_list("set-cookie") if h.startswith(f"{COOKIE}="))
    first, *attributes = [part.strip() for part in header.split(";")]
    out = {"value": first.partition("=")[2]}
    for attribute in attributes:
        name, _, value = attribute.partition("=")
        out[name.lower()] = value
    return out


def _csrf(page: httpx.Response) -> str:
    found = _CSRF.search(page.text)
    assert found, page.text
    return found.group(1)


def _payload(cookie_value: str) -> dict:
    body = cookie_value.split(".")[0]
    return json.loads(base64.urlsafe_b64decode(body + "=" * (-len(body) % 4)))


@pytest.fixture
def jobs(authed: LiveServer, tokens: dict[str, str], tmp_path: Path) -> dict[str, str]:
    """One queued job of alice's and one of bob's (ids by user)."""
    out = {}
    for user in ("alice", "bob"):
        with authed.client(tokens[user]) as client:
            dataset = ready_dataset(client, tmp_path)
            out[user] = submit(client, dataset["id"])["id"]
    return out


# -- signing in ------------------------------------------------------------------------------


def test_a_live_token_gets_a_strict_httponly_cookie_for_ui_only(authed, tokens):
    with _browser(authed) as browser:
        form = browser.get("/ui/login")
        assert form.status_code == 200
        assert 'action="/ui/login"' in form.text
        assert 'type="password"' in form.text
        response = _sign_in(authed, browser, tokens["alice"], "/ui/jobs?status=queued")
        assert response.status_code == 303
        assert response.headers["location"] == "/ui/jobs?status=queued"
        cookie = _set_cookie(response)
        assert "httponly" in cookie
        assert cookie["samesite"].lower() == "strict"
        assert cookie["path"] == "/ui"
        assert "secure" not in cookie  # plain http here; see the https test below
        assert 12 * 3600 - 5 <= int(cookie["max-age"]) <= 12 * 3600
        payload = _payload(cookie["value"])
        assert payload["t"] == authed.store.token_id(tokens["alice"])  # names the token id
        assert payload["u"] == "alice"
        assert tokens["alice"] not in cookie["value"]  # never the token itself

        page = browser.get("/ui/jobs")
        assert page.status_code == 200
        assert "Signed in as <strong>alice</strong>" in page.text
        assert 'action="/ui/logout"' in page.text
        assert page.headers["x-frame-options"] == "DENY"
        assert "frame-ancestors 'none'" in page.headers["content-security-policy"]
        assert browser.get("/ui/login").status_code == 303  # already signed in: go on


def test_the_cookie_is_secure_over_https(authed, tokens):
    # uvicorn trusts X-Forwarded-Proto from a proxy on loopback: the request is https
    origin = authed.url.replace("http://", "https://")
    with _browser(authed) as browser:
        response = browser.post(
            "/ui/login",
            data={"token": tokens["alice"]},
            headers={"Origin": origin, "X-Forwarded-Proto": "https"},
        )
    assert response.status_code == 303, response.text
    assert "secure" in _set_cookie(response)


def test_unknown_revoked_and_expired_tokens_get_no_cookie(authed, tokens):
    store = authed.store
    revoked = store.create_token("alice")
    store.revoke_token(store.token_id(revoked))
    expired = store.create_token("alice", expires_in_s=0.2)
    while store.authenticate(expired).status is not TokenStatus.EXPIRED:
        time.sleep(0.05)
    cases = [
        ("icgd_" + "0" * 43, 401, "not known"),
        (tokens["alice"][:-2], 401, "not known"),
        (revoked, 401, "was revoked"),
        (expired, 401, "expired"),
        ("", 400, "Enter an API token"),
    ]
    with _browser(authed) as browser:
        for token, status, why in cases:
            response = _sign_in(authed, browser, token)
            assert response.status_code == status, (token, response.text)
            assert why in response.text
            assert "set-cookie" not in response.headers
            assert token not in response.text or not token
        assert not browser.cookies


def test_the_cookie_never_outlives_its_token(authed):
    short = authed.store.create_token("carol", expires_in_s=600)
    with _browser(authed) as browser:
        cookie = _set_cookie(_sign_in(authed, browser, short))
    assert int(cookie["max-age"]) <= 600
    token = next(t for t in authed.store.list_tokens("carol"))
    assert _payload(cookie["value"])["exp"] <= token.expires.timestamp()


def test_the_session_lifetime_setting_is_enforced_by_the_server(tmp_path):
    # No clock is waited on: the lifetime is read from the signed cookie, and the server's
    # refusal of an expired session is shown with a cookie signed (with the server's own
    # key) as issued an hour ago.
    tokens = {"alice": ""}
    with live_server(tmp_path / "storage", tokens=tokens, ui_session_s=600) as server:
        with _browser(server) as browser:
            value = _set_cookie(_sign_in(server, browser, tokens["alice"]))["value"]
        claims = _payload(value)
        assert claims["exp"] - claims["iat"] == 600
        keeper = SessionKeeper(server.storage / KEY_FILE, server.storage / ENDED_FILE)
        stale, _ = keeper.issue("alice", claims["t"], 600, None, now=time.time() - 3600)
        with _browser(server) as copy:  # a client that ignores Max-Age
            assert copy.get("/ui/jobs", headers=_cookie_header(value)).status_code == 200
            late = copy.get("/ui/jobs", headers=_cookie_header(stale))
    assert late.status_code == 401
    assert "session expired" in late.text


def test_sign_in_refuses_a_foreign_origin_and_foreign_redirects(authed, tokens):
    with _browser(authed) as browser:
        forged = browser.post(
            "/ui/login",
            data={"token": tokens["alice"]},
            headers={"Origin": "https://evil.example"},
        )
        assert forged.status_code == 403
        assert "set-cookie" not in forged.headers
        no_origin = browser.post("/ui/login", data={"token": tokens["alice"]})
        assert no_origin.status_code == 403
        for target in ("https://evil.example/ui/jobs", "//evil.example/x", "/v1/jobs", "/ui/login"):
            response = _sign_in(authed, browser, tokens["alice"], target)
            assert response.status_code == 303
            assert response.headers["location"] == "/ui/jobs", target


def test_a_forged_or_tampered_cookie_does_not_authenticate(authed, tokens):
    with _browser(authed) as browser:
        value = _set_cookie(_sign_in(authed, browser, tokens["alice"]))["value"]
    body, signature = value.split(".")
    payload = _payload(value)
    payload["u"] = "bob"
    as_bob = base64.urlsafe_b64encode(json.dumps(payload).encode()).rstrip(b"=").decode()
    with _browser(authed) as other:
        for forged in (f"{as_bob}.{signature}", f"{body}.{signature[:-2]}xx", "x", body):
            response = other.get("/ui/jobs", headers=_cookie_header(forged))
            assert response.status_code == 401, forged
            assert "Sign-in needed" in response.text
            assert "Signed in as" not in response.text


def test_the_key_is_private_and_sessions_survive_a_restart(tmp_path):
    tokens = {"alice": ""}
    storage = tmp_path / "storage"
    with live_server(storage, tokens=tokens) as server:
        key = storage / KEY_FILE
        assert key.is_file()  # generated at the first start
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
        secret = key.read_bytes()
        with _browser(server) as browser:
            value = _set_cookie(_sign_in(server, browser, tokens["alice"]))["value"]
    key.chmod(0o644)  # loosened by hand: made private again at the next start
    with live_server(storage) as again, _browser(again) as browser:
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
        assert key.read_bytes() == secret
        page = browser.get("/ui/jobs", headers=_cookie_header(value))
        assert page.status_code == 200
        assert "Signed in as <strong>alice</strong>" in page.text


# -- what a session sees -----------------------------------------------------------------------


def test_pages_show_only_the_signed_in_users_jobs(authed, tokens, jobs):
    with _signed_in(authed, tokens["alice"]) as alice:
        listing = alice.get("/ui/jobs")
        assert listing.status_code == 200
        assert jobs["alice"] in listing.text
        assert jobs["bob"] not in listing.text
        assert "Jobs of alice: 1–1 of 1" in listing.text
        assert alice.get(f"/ui/jobs/{jobs['alice']}").status_code == 200
        for path in ("", "/status", "/events", "/previews/phase.png", "/results.zip"):
            assert alice.get(f"/ui/jobs/{jobs['bob']}{path}").status_code == 404, path
        status = alice.get(f"/ui/jobs/{jobs['alice']}/status")
        assert status.status_code == 200
        assert status.json()["id"] == jobs["alice"]
        assert status.json()["owner"] == "alice"


def test_the_live_page_routes_work_with_the_cookie(authed, tokens, jobs):
    run_as_worker(authed.store, jobs["alice"], authed.storage)
    with _signed_in(authed, tokens["alice"]) as alice:
        page = alice.get(f"/ui/jobs/{jobs['alice']}")
        assert f'src="/ui/jobs/{jobs["alice"]}/previews/phase.png' in page.text
        assert f'href="/ui/jobs/{jobs["alice"]}/results.zip"' in page.text
        with alice.stream("GET", f"/ui/jobs/{jobs['alice']}/events") as events:
            assert events.status_code == 200
            assert events.headers["content-type"].startswith("text/event-stream")
            text = "".join(events.iter_text())
        assert "event: progress" in text
        assert "event: end" in text
        preview = alice.get(f"/ui/jobs/{jobs['alice']}/previews/phase.png")
        assert preview.status_code == 200
        assert preview.headers["content-type"] == "image/png"
        archive = alice.get(f"/ui/jobs/{jobs['alice']}/results.zip")
        assert archive.status_code == 200
        assert archive.content[:2] == b"PK"


def test_the_cookie_does_not_authenticate_the_json_api(authed, tokens, jobs):
    with _browser(authed) as browser:
        value = _set_cookie(_sign_in(authed, browser, tokens["alice"]))["value"]
    with _browser(authed, headers=_cookie_header(value)) as cookie_only:
        assert cookie_only.get("/ui/jobs").status_code == 200  # the cookie is good on /ui
        for method, path in [
            ("GET", "/v1/jobs"),
            ("GET", f"/v1/jobs/{jobs['alice']}"),
            ("GET", f"/v1/jobs/{jobs['alice']}/events"),
            ("POST", f"/v1/jobs/{jobs['alice']}/cancel"),
            ("DELETE", f"/v1/jobs/{jobs['alice']}"),
            ("GET", "/v1/datasets"),
        ]:
            response = cookie_only.request(method, path, headers={"Origin": authed.url})
            assert response.status_code == 401, (method, path)
            assert response.headers["WWW-Authenticate"].startswith("Bearer")
    job = authed.store.get_job(jobs["alice"])
    assert (job.status, job.cancel_requested) == (JobStatus.QUEUED, False)


# -- the forms: cancel and sign out --------------------------------------------------------


def test_cancel_through_the_form_with_the_csrf_token(authed, tokens, jobs):
    job_id = jobs["alice"]
    with _signed_in(authed, tokens["alice"]) as alice:
        page = alice.get(f"/ui/jobs/{job_id}")
        csrf = _csrf(page)
        assert f'action="/ui/jobs/{job_id}/cancel"' in page.text
        response = alice.post(
            f"/ui/jobs/{job_id}/cancel", data={"csrf": csrf}, headers={"Origin": authed.url}
        )
        assert response.status_code == 303, response.text
        assert response.headers["location"] == f"/ui/jobs/{job_id}"
        assert "cancelled" in alice.get(f"/ui/jobs/{job_id}").text
    assert authed.store.get_job(job_id).status is JobStatus.CANCELLED


def test_cancel_without_csrf_or_from_another_origin_is_refused(authed, tokens, jobs):
    job_id = jobs["alice"]
    with _signed_in(authed, tokens["alice"]) as alice, _signed_in(authed, tokens["bob"]) as bob:
        csrf = _csrf(alice.get(f"/ui/jobs/{job_id}"))
        bobs_csrf = _csrf(bob.get("/ui/jobs"))
        url = f"/ui/jobs/{job_id}/cancel"
        same = {"Origin": authed.url}
        for data, headers in [
            ({}, same),  # no CSRF token
            ({"csrf": ""}, same),
            ({"csrf": csrf[:-1] + ("A" if csrf[-1] != "A" else "B")}, same),
            ({"csrf": bobs_csrf}, same),  # another session's token
            ({"csrf": csrf}, {"Origin": "https://evil.example"}),  # a forged cross-site POST
            ({"csrf": csrf}, {"Origin": "null"}),
            ({"csrf": csrf}, {"Referer": "https://evil.example/page"}),
            ({"csrf": csrf}, {"Origin": authed.url.replace("127.0.0.1", "localhost")}),
            ({"csrf": csrf}, {}),  # neither Origin nor Referer
        ]:
            response = alice.post(url, data=data, headers=headers)
            assert response.status_code == 403, (data, headers)
        assert authed.store.get_job(job_id).status is JobStatus.QUEUED
        # a same-origin Referer stands in for a missing Origin
        response = alice.post(
            url, data={"csrf": csrf}, headers={"Referer": f"{authed.url}/ui/jobs/{job_id}"}
        )
        assert response.status_code == 303
    assert authed.store.get_job(job_id).status is JobStatus.CANCELLED


def test_sign_out_ends_the_session_and_every_copy_of_its_cookie(authed, tokens, jobs):
    with _signed_in(authed, tokens["alice"]) as alice:
        value = alice.cookies.get(COOKIE)
        csrf = _csrf(alice.get("/ui/jobs"))
        refused = alice.post("/ui/logout", data={}, headers={"Origin": authed.url})
        assert refused.status_code == 403  # no CSRF token: a forged sign-out
        forged = alice.post(
            "/ui/logout", data={"csrf": csrf}, headers={"Origin": "https://evil.example"}
        )
        assert forged.status_code == 403
        assert alice.get("/ui/jobs").status_code == 200  # still signed in
        response = alice.post("/ui/logout", data={"csrf": csrf}, headers={"Origin": authed.url})
        assert response.status_code == 303
        assert response.headers["location"].startswith("/ui/login")
        cleared = _set_cookie(response)
        assert cleared["value"] in ("", '""')
        assert cleared["max-age"] == "0"
        assert not alice.cookies.get(COOKIE)
        assert "You are signed out" in alice.get(response.headers["location"]).text
        assert alice.get("/ui/jobs").status_code == 401
    with _browser(authed, headers=_cookie_header(value)) as stolen:  # a copy kept elsewhere
        page = stolen.get("/ui/jobs")
        assert page.status_code == 401
        assert "signed out" in page.text
        assert stolen.get(f"/ui/jobs/{jobs['alice']}/status").status_code == 401
    assert (authed.storage / ENDED_FILE).is_file()
    # the sign-out is kept in the storage folder: another server process on it (or this one
    # after a restart) refuses the cookie too
    with live_server(authed.storage) as again:
        with _browser(again, headers=_cookie_header(value)) as stolen:
            assert stolen.get("/ui/jobs").status_code == 401
        with _signed_in(again, tokens["alice"]) as fresh:  # a new sign-in works
            assert fresh.get("/ui/jobs").status_code == 200


def test_revoking_the_token_ends_its_sessions_at_once(authed, tokens, jobs):
    with _signed_in(authed, tokens["alice"]) as alice:
        assert alice.get("/ui/jobs").status_code == 200
        csrf = _csrf(alice.get(f"/ui/jobs/{jobs['alice']}"))
        token_id = authed.store.token_id(tokens["alice"])
        authed.store.revoke_token(token_id)
        page = alice.get("/ui/jobs")  # the very next request
        assert page.status_code == 401
        assert f"token {token_id} it was made from was revoked" in page.text
        assert 'action="/ui/login"' in page.text  # the sign-in form, right there
        assert alice.get(f"/ui/jobs/{jobs['alice']}/status").status_code == 401
        response = alice.post(
            f"/ui/jobs/{jobs['alice']}/cancel", data={"csrf": csrf}, headers={"Origin": authed.url}
        )
        assert response.status_code == 401
    assert authed.store.get_job(jobs["alice"]).status is JobStatus.QUEUED


def test_an_expiring_tokens_session_ends_when_the_token_expires(authed):
    # No clock is waited on: once signed in, the token's expiry is moved into the past in the
    # store itself (SQLite keeps microseconds since the epoch), as time would.
    token = authed.store.create_token("carol", expires_in_s=3600)
    with _signed_in(authed, token) as carol:
        assert carol.get("/ui/jobs").status_code == 200
        value = carol.cookies.get(COOKIE)
    past_us = int((time.time() - 1) * 1e6)
    with sqlite3.connect(authed.storage / "icgd.db") as db:
        db.execute(
            "UPDATE tokens SET expires = ? WHERE id = ?", (past_us, authed.store.token_id(token))
        )
    with _browser(authed, headers=_cookie_header(value)) as late:
        page = late.get("/ui/jobs")
    assert page.status_code == 401
    assert "expired" in page.text


def test_bearer_requests_to_the_pages_behave_as_before(authed, tokens, jobs):
    with authed.client(tokens["alice"]) as alice:
        page = alice.get("/ui/jobs")
        assert page.status_code == 200
        assert jobs["alice"] in page.text
        # a bearer header cannot be forged cross-site: no CSRF token needed
        response = alice.post(f"/ui/jobs/{jobs['alice']}/cancel")
        assert response.status_code == 303
    with authed.client("icgd_nope") as nope:
        assert nope.get("/ui/jobs").status_code == 401


# -- open mode ---------------------------------------------------------------------------------


def test_open_mode_needs_no_sign_in_but_its_forms_are_csrf_safe(live, tmp_path):
    with live.client() as api:
        dataset = ready_dataset(api, tmp_path)
        job_id = submit(api, dataset["id"])["id"]
    with _browser(live) as browser:
        listing = browser.get("/ui/jobs")
        assert listing.status_code == 200
        assert job_id in listing.text
        assert "open mode" in listing.text
        assert "No sign-in needed" in browser.get("/ui/login").text
        page = browser.get(f"/ui/jobs/{job_id}")
        csrf = _csrf(page)
        url = f"/ui/jobs/{job_id}/cancel"
        assert browser.post(url, data={"csrf": csrf}).status_code == 403  # no Origin
        forged = browser.post(url, data={"csrf": csrf}, headers={"Origin": "http://evil.example"})
        assert forged.status_code == 403
        assert browser.post(url, data={}, headers={"Origin": live.url}).status_code == 403
        assert live.store.get_job(job_id).status is JobStatus.QUEUED
        done = browser.post(url, data={"csrf": csrf}, headers={"Origin": live.url})
        assert done.status_code == 303
    assert live.store.get_job(job_id).status is JobStatus.CANCELLED
