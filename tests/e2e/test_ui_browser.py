"""The job pages in a real headless Chromium, driven over the DevTools protocol.

The page must load, show progress that changes while a job runs (without a reload), decode
its preview images once the job is done, and render a non-blank screenshot. The DevTools
protocol is spoken over a websocket with aiohttp (already a dependency of the ``results``
extra), so no browser-automation library is needed.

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

pytestmark = pytest.mark.browser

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
        deadline = time.monotonic() + timeout_s
        while True:
            value = await self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise TimeoutError(f"never true: {expression}")
            await asyncio.sleep(0.1)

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
    with start_serve(tmp_path / "storage") as running:
        yield running


async def _watch_job_page(port: int, url: str, job_id: str, shot: Path) -> dict:
    session, ws = await _page_session(port)
    try:
        tab = DevTools(ws)
        await tab.call("Page.enable")
        await tab.call("Runtime.enable")
        await tab.call(
            "Emulation.setDeviceMetricsOverride",
            width=_VIEW[0], height=_VIEW[1], deviceScaleFactor=1, mobile=False,
        )

        await tab.goto(f"{url}/ui/jobs")
        listed = await tab.evaluate(
            f"!!document.querySelector('tr[data-job-id=\"{job_id}\"] "
            f"a[href=\"/ui/jobs/{job_id}\"]')"
        )

        await tab.goto(f"{url}/ui/jobs/{job_id}")
        title = await tab.evaluate("document.title")
        progress: list[float] = []
        statuses: list[str] = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            value, status = await tab.evaluate(
                "[document.getElementById('overall').value,"
                " document.querySelector('#job [data-field=status]').textContent]"
            )
            progress.append(float(value))
            statuses.append(status)
            if status in ("succeeded", "failed", "cancelled"):
                break
            await asyncio.sleep(0.2)
        await tab.wait_for(
            "Array.from(document.querySelectorAll('figure[data-preview]:not([hidden]) img'))"
            ".some(i => i.complete && i.naturalWidth > 0)",
            timeout_s=30,
        )
        await asyncio.sleep(0.5)  # let the remaining previews finish decoding
        images = await tab.evaluate(
            "Array.from(document.querySelectorAll('figure[data-preview]')).map(f => ({"
            " name: f.dataset.preview, hidden: f.hidden,"
            " width: f.querySelector('img').naturalWidth,"
            " complete: f.querySelector('img').complete}))"
        )
        stage_rows = await tab.evaluate(
            "Array.from(document.querySelectorAll('tbody[data-field=stages] tr')).map(r => ["
            " r.dataset.stage, r.querySelector('[data-field=stage-status]').textContent])"
        )
        png = await tab.call("Page.captureScreenshot", format="png")
        shot.write_bytes(base64.b64decode(png["data"]))
        return {
            "listed": listed,
            "title": title,
            "progress": progress,
            "statuses": statuses,
            "images": images,
            "stages": stage_rows,
        }
    finally:
        await ws.close()
        await session.close()


def test_job_page_updates_live_and_shows_previews(server, browser, tmp_path):
    from PIL import Image, ImageStat

    sim = simulated_h5(tmp_path / "ui.h5", (10, 10), seed=3, case="mixture")
    schedule = {"A": 5, "B": 300, "C": 340, "final": 10}  # a few seconds: several updates
    with Client(server.url, options=client_options(tmp_path / "uploads.json")) as client:
        dataset = client.upload(tmp_path / "ui.h5", progress=False)
        job = client.submit(dataset, job_config(sim, schedule=schedule))
        shot = tmp_path / "job-page.png"
        seen = asyncio.run(_watch_job_page(browser, server.url, job.id, shot))
        final = job.status()

    assert seen["listed"], "the job list links to the job page"
    assert seen["title"].startswith("Job ")
    assert final["status"] == "succeeded"
    assert seen["statuses"][-1] == "succeeded"  # updated in place, no reload
    running = [p for p, s in zip(seen["progress"], seen["statuses"], strict=True)
               if s == "running"]
    assert len(set(running)) >= 2, f"progress never changed while running: {seen['progress']}"
    assert seen["progress"] == sorted(seen["progress"])
    assert seen["progress"][-1] == pytest.approx(1.0)
    assert [s for _, s in seen["stages"]] == ["done"] * len(seen["stages"])
    decoded = {i["name"]: i["width"] for i in seen["images"] if not i["hidden"]}
    assert decoded.get("phase", 0) > 0, seen["images"]
    assert all(width > 0 for width in decoded.values()), seen["images"]

    image = Image.open(io.BytesIO(shot.read_bytes()))
    assert image.size == _VIEW
    stat = ImageStat.Stat(image.convert("L"))
    assert stat.stddev[0] > 10, "the screenshot is blank"
