"""``icgd serve`` as a real process: it serves, refuses to run open on a public address and
stops cleanly on SIGTERM and Ctrl-C (SIGINT)."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(storage: Path, *extra: str) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "icgd",
            "serve",
            "--storage",
            str(storage),
            "--port",
            str(port),
            "--log-level",
            "warning",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while True:
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            _out, err = proc.communicate()
            raise AssertionError(f"icgd serve did not come up:\n{err}")
        time.sleep(0.1)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("workers", ["0", "1"])
def test_serve_answers_and_stops_cleanly(tmp_path, sig, workers):
    storage = tmp_path / "storage"
    proc, url = _start(storage, "--workers", workers)
    try:
        info = httpx.get(url + "/v1/service-info").json()
        assert info["auth"] == "open"
        assert (storage / "icgd.db").is_file()
        assert (storage / "uploads").is_dir()
        proc.send_signal(sig)
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "stopping" in err
    with pytest.raises(httpx.TransportError):
        httpx.get(url + "/healthz", timeout=1)


def test_serve_refuses_open_mode_on_a_public_address(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "icgd",
            "serve",
            "--storage",
            str(tmp_path),
            "--host",
            "0.0.0.0",
            "--port",
            str(_free_port()),
            "--workers",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "refusing to start" in out.stderr
    assert "icgd token create" in out.stderr
