"""The job pages in a real headless Chromium, driven over the DevTools protocol.

On a server with API tokens (as every non-loopback deployment is), the browser signs in with
a token on ``/ui/login`` and gets an HttpOnly, SameSite=Strict session cookie; the job list
then shows only that user's jobs, the job page shows progress that changes while a job runs
(without a reload) and decodes its previews once it is done, a second job is cancelled
through the page's form (after the confirmation dialog), and signing out ends the session.
Screenshots of the sign-in page and of the signed-in job page must not be blank; set
``ICGD_UI_SCREENSHOTS=/some/folder`` to keep them there. The DevTools protocol is spoken
over a websocket with aiohttp (already a dependency of the ``results`` extra), so no
browser-automation library is needed.

Skipped when Chromium is absent, unless ``CI=true`` (then it fails).
"""

from __future__ import annotations

import asyncio
import base64
import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

_CLIENT_TESTS = str(Path(__file__).resolve().parents[1] / "client")
if _CLIENT_TESTS not in sys.path:
    sys.path.insert(0, _CLIENT_TESTS)

from _client_testkit import client_options, job_config, simulated_h5  # noqa: E402
from _serve import start_serve  # noqa: E402

from icgd.client import Client  # noqa: E402
from service.settings import Settings  # noqa: E402
from worker.store import open_store  # noqa: E402

pytestmark = [pytest.mark.browser, pytest.mark.slow]

_CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--remote-debugging-port=0",
    "--window-size=1200,1600",
)
_VIEW = (1200, 1600)


def _chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None and Path("/usr/bin/chromium").exists():
        found = "/usr/bin/chromium"
    if found is None:
        if os.environ.get("CI") == "true":
            pytest.fail("Chromium is needed for the browser test (apt-get install chromium)")
        pytest.skip("Chromium is not installed (apt-get install chromium)")
    return found


class DevTools:
    """A minimal DevTools-protocol session on one page target."""

    def __init__(self, ws: Any):
        self.ws = ws
        self.next_id = 0
        self.events: list[dict] = []

    async def call(self, method: str, timeout_s: float = 30.0, **params: Any) -> dict:
        self.next_id += 1
        mine = self.next_id
        await self.ws.send_str(json.dumps({"id": mine, "method": method, "params": params}))
        deadline = time.monotonic() + timeout_s
        while True:
            message = await self.ws.receive_json(timeout=max(0.1, deadline - time.monotonic()))
            if message.get("id") == mine:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            self.events.append(message)

    async def evaluate(self, expression: str) -> Any:
        result = await self.call(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True
        )
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    async def wait_for(self, expression: str, timeout_s: float = 30.0) -> Any:
        """The first truthy value of ``expression``; a page that is navigating (its context
        destroyed mid-evaluation) is asked again."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                value = await self.evaluate(expression)
            except RuntimeError:
                value = None
            if value:
                return value
            if time.monotonic() > deadline:
                raise TimeoutError(f"never true: {expression}")
            await asyncio.sleep(0.1)

    async def wait_event(self, method: str, timeout_s: float = 15.0) -> dict:
        """The next protocol event called ``method`` (one already received counts)."""
        deadline = time.monotonic() + timeout_s
        while True:
            for i, event in enumerate(self.events):
                if event.get("method") == method:
                    return self.events.pop(i)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"no {method} event")
            self.events.append(await self.ws.receive_json(timeout=remaining))

    async def click_later(self, selector: str) -> None:
        """Click ``selector`` from a timer, so that a dialog it opens cannot block this call."""
        await self.evaluate(
            f"setTimeout(() => document.querySelector({json.dumps(selector)}).click(), 0); true"
        )

    async def screenshot(self, path: Path) -> None:
        png = await self.call("Page.captureScreenshot", format="png")
        path.write_bytes(base64.b64decode(png["data"]))

    async def cookies(self, url: str) -> list[dict]:
        return (await self.call("Network.getCookies", urls=[url]))["cookies"]

    async def goto(self, url: str) -> None:
        await self.call("Page.navigate", url=url)
        await self.wait_for("document.readyState === 'complete'")


async def _page_session(port: int):
    import aiohttp

    session = aiohttp.ClientSession()
    async with session.get(f"http://127.0.0.1:{port}/json/list") as response:
        targets = await response.json()
    page = next(t for t in targets if t.get("type") == "page")
    ws = await session.ws_connect(page["webSocketDebuggerUrl"], max_msg_size=64 * 2**20)
    return session, ws


def _devtools_port(profile: Path, process: subprocess.Popen, timeout_s: float = 30.0) -> int:
    marker = profile / "DevToolsActivePort"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"chromium exited with {process.returncode}")
        if marker.exists():
            text = marker.read_text().split()
            if text:
                return int(text[0])
        time.sleep(0.1)
    raise TimeoutError("chromium did not open its DevTools port")


@pytest.fixture
def browser(tmp_path):
    """A headless Chromium with a throw-away profile; yields its DevTools port."""
    binary = _chromium()
    profile = tmp_path / "profile"
    profile.mkdir()
    log = (tmp_path / "chromium.log").open("wb")
    process = subprocess.Popen(
        [binary, *_CHROMIUM_FLAGS, f"--user-data-dir={profile}", "about:blank"],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        yield _devtools_port(profile, process)
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)
        log.close()


@pytest.fixture
def server(tmp_path):
    """``icgd serve`` (one worker slot) whose store holds a token for alice and one for bob,
    so it is not open: the pages need a sign-in. Yields (server, tokens)."""
    storage = tmp_path / "storage"
    storage.mkdir()
    with open_store(Settings(storage_dir=storage).store_url) as store:
        tokens = {user: store.create_token(user) for user in ("alice", "bob")}
    with start_serve(storage) as running:
        yield running, tokens


def _shots(tmp_path: Path) -> Path:
    folder = Path(os.environ.get("ICGD_UI_SCREENSHOTS") or tmp_path)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


_SIGNED_IN = "document.querySelector('header .account strong')?.textContent"
_STATUS = "document.querySelector('#job [data-field=status]')?.textContent"


async def _sign_in(tab: DevTools, token: str) -> None:
    await tab.evaluate(
        f"document.getElementById('token').value = {json.dumps(token)};"
        " document.querySelector('#login button').click(); true"
    )


async def _browse(port: int, url: str, token: str, ids: dict[str, str], shots: Path) -> dict:
    session, ws = await _page_session(port)
    seen: dict[str, Any] = {}
    try:
        tab = DevTools(ws)
        await tab.call("Page.enable")
        await tab.call("Runtime.enable")
        await tab.call("Network.enable")
        await tab.call(
            "Emulation.setDeviceMetricsOverride",
            width=_VIEW[0],
            height=_VIEW[1],
            deviceScaleFactor=1,
            mobile=False,
        )

        # not signed in: the job list answers with the sign-in form
        await tab.goto(f"{url}/ui/jobs")
        seen["gate"] = await tab.evaluate(
            "[document.title, !!document.querySelector('form#login input[name=token]')]"
        )
        await tab.goto(f"{url}/ui/login")
        seen["login_title"] = await tab.evaluate("document.title")
        await tab.screenshot(shots / "icgd-ui-login.png")
        await _sign_in(tab, token[:-3] + "xyz")  # a wrong token: refused, said so
        seen["wrong"] = await tab.wait_for(
            "location.pathname === '/ui/login' && document.readyState === 'complete'"
            " && document.querySelector('.notice')?.textContent"
        )

        await _sign_in(tab, token)
        await tab.wait_for(
            "location.pathname === '/ui/jobs' && document.readyState === 'complete'"
            f" && {_SIGNED_IN}"
        )
        seen["user"] = await tab.evaluate(_SIGNED_IN)
        seen["cookies"] = await tab.cookies(f"{url}/ui/jobs")
        seen["api_cookies"] = await tab.cookies(f"{url}/v1/jobs")
        seen["listed"] = await tab.evaluate(
            "Array.from(document.querySelectorAll('tr[data-job-id]')).map(r => r.dataset.jobId)"
        )
        seen["linked"] = await tab.evaluate(
            f'!!document.querySelector(\'tr[data-job-id="{ids["watch"]}"] '
            f'a[href="/ui/jobs/{ids["watch"]}"]\')'
        )

        # the live page, through a whole run
        await tab.goto(f"{url}/ui/jobs/{ids['watch']}")
        seen["title"] = await tab.evaluate("document.title")
        progress: list[float] = []
        statuses: list[str] = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            value, status = await tab.evaluate(
                f"[document.getElementById('overall').value, {_STATUS}]"
            )
            progress.append(float(value))
            statuses.append(status)
            if status in ("succeeded", "failed", "cancelled"):
                break
            await asyncio.sleep(0.2)
        seen["progress"], seen["statuses"] = progress, statuses
        await tab.wait_for(
            "Array.from(document.querySelectorAll('figure[data-preview]:not([hidden]) img'))"
            ".some(i => i.complete && i.naturalWidth > 0)",
            timeout_s=30,
        )
        await asyncio.sleep(0.5)  # let the remaining previews finish decoding
        seen["images"] = await tab.evaluate(
            "Array.from(document.querySelectorAll('figure[data-preview]')).map(f => ({"
            " name: f.dataset.preview, hidden: f.hidden,"
            " width: f.querySelector('img').naturalWidth,"
            " complete: f.querySelector('img').complete}))"
        )
        seen["stages"] = await tab.evaluate(
            "Array.from(document.querySelectorAll('tbody[data-field=stages] tr')).map(r => ["
            " r.dataset.stage, r.querySelector('[data-field=stage-status]').textContent])"
        )
        await tab.screenshot(shots / "icgd-ui-job-signed-in.png")

        # the second job: cancelled through the page's form, after the confirmation dialog
        await tab.goto(f"{url}/ui/jobs/{ids['cancel']}")
        seen["before_cancel"] = await tab.evaluate(_STATUS)
        await tab.click_later("form[data-action=cancel] button")
        dialog = await tab.wait_event("Page.javascriptDialogOpening")
        seen["dialog"] = dialog["params"]["message"]
        await tab.call("Page.handleJavaScriptDialog", accept=True)
        seen["after_cancel"] = await tab.wait_for(
            f"document.readyState === 'complete' && {_STATUS} === 'cancelled' && {_STATUS}",
            timeout_s=30,
        )
        seen["cancel_form_gone"] = await tab.evaluate(
            "!document.querySelector('form[data-action=cancel]')"
        )

        # signing out ends the session
        await tab.click_later("form.logout button")
        seen["signed_out"] = await tab.wait_for(
            "location.pathname === '/ui/login' && document.readyState === 'complete'"
            " && document.querySelector('.notice')?.textContent"
        )
        seen["cookies_after"] = await tab.cookies(f"{url}/ui/jobs")
        await tab.goto(f"{url}/ui/jobs")
        seen["after_logout"] = await tab.evaluate(
            "[document.title, document.querySelectorAll('tr[data-job-id]').length]"
        )
        return seen
    finally:
        await ws.close()
        await session.close()


def _not_blank(path: Path) -> None:
    from PIL import Image, ImageStat

    image = Image.open(io.BytesIO(path.read_bytes()))
    assert image.size == _VIEW
    stat = ImageStat.Stat(image.convert("L"))
    assert stat.stddev[0] > 10, f"the screenshot {path.name} is blank"


def test_sign_in_live_job_page_cancel_and_sign_out(server, browser, tmp_path):
    serve, tokens = server
    sim = simulated_h5(tmp_path / "ui.h5", (10, 10), seed=3, case="mixture")
    schedule = {"A": 5, "B": 300, "C": 340, "final": 10}  # a few seconds: several updates
    long = {"A": 5, "B": 30000, "C": 30000, "final": 10}  # runs until cancelled
    options = client_options(tmp_path / "uploads.json")
    with (
        Client(serve.url, tokens["alice"], options=options) as alice,
        Client(serve.url, tokens["bob"], options=options) as bob,
    ):
        bobs = bob.submit(bob.upload(tmp_path / "ui.h5", progress=False), job_config(sim))
        bobs.cancel()  # queued: cancelled at once, never runs; still bob's job
        dataset = alice.upload(tmp_path / "ui.h5", progress=False)
        watched = alice.submit(dataset, job_config(sim, schedule=schedule))
        doomed = alice.submit(dataset, job_config(sim, schedule=long))
        ids = {"watch": watched.id, "cancel": doomed.id}
        shots = _shots(tmp_path)
        seen = asyncio.run(_browse(browser, serve.url, tokens["alice"], ids, shots))
        final = watched.status()
        cancelled = doomed.status()

    assert seen["gate"] == ["Sign-in needed · icgd", True]
    assert seen["login_title"] == "Sign in · icgd"
    assert "not known" in seen["wrong"]
    assert seen["user"] == "alice"
    (cookie,) = [c for c in seen["cookies"] if c["name"] == "icgd_session"]
    assert cookie["httpOnly"]
    assert cookie["sameSite"] == "Strict"
    assert cookie["path"] == "/ui"
    assert not [c for c in seen["api_cookies"] if c["name"] == "icgd_session"]  # not on /v1
    assert sorted(seen["listed"]) == sorted(ids.values())  # alice's jobs, not bob's
    assert bobs.id not in seen["listed"]
    assert seen["linked"], "the job list links to the job page"

    assert seen["title"].startswith("Job ")
    assert final["status"] == "succeeded"
    assert seen["statuses"][-1] == "succeeded"  # updated in place, no reload
    running = [p for p, s in zip(seen["progress"], seen["statuses"], strict=True) if s == "running"]
    assert len(set(running)) >= 2, f"progress never changed while running: {seen['progress']}"
    assert seen["progress"] == sorted(seen["progress"])
    assert seen["progress"][-1] == pytest.approx(1.0)
    assert [s for _, s in seen["stages"]] == ["done"] * len(seen["stages"])
    decoded = {i["name"]: i["width"] for i in seen["images"] if not i["hidden"]}
    assert decoded.get("phase", 0) > 0, seen["images"]
    assert all(width > 0 for width in decoded.values()), seen["images"]

    assert seen["before_cancel"] in ("queued", "running")
    assert "Cancel job" in seen["dialog"]
    assert seen["after_cancel"] == "cancelled"
    assert seen["cancel_form_gone"]
    assert cancelled["status"] == "cancelled"

    assert "signed out" in seen["signed_out"]
    assert not [c for c in seen["cookies_after"] if c["name"] == "icgd_session"]
    assert seen["after_logout"] == ["Sign-in needed · icgd", 0]

    for name in ("icgd-ui-login.png", "icgd-ui-job-signed-in.png"):
        _not_blank(shots / name)
