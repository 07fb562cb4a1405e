"""``icgd serve`` as a real process: it serves, refuses to run open on a public address and
stops cleanly on SIGTERM and Ctrl-C (SIGINT)."""

from __future__ import annotations

import signal
import subprocess

import httpx
import pytest
from _serve import free_port, icgd_command, start_serve


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("workers", [0, 1])
def test_serve_answers_and_stops_cleanly(tmp_path, sig, workers):
    storage = tmp_path / "storage"
    with start_serve(storage, workers=workers) as server:
        info = httpx.get(server.url + "/v1/service-info").json()
        assert info["auth"] == "open"
        assert (storage / "icgd.db").is_file()
        assert (storage / "uploads").is_dir()
        server.proc.send_signal(sig)
        server.proc.wait(timeout=60)
    err = server.stderr()
    assert server.proc.returncode == 0, err
    assert "stopping" in err
    with pytest.raises(httpx.TransportError):
        httpx.get(server.url + "/healthz", timeout=1)


def test_serve_refuses_open_mode_on_a_public_address(tmp_path):
    out = subprocess.run(
        icgd_command(
            "serve",
            "--storage",
            str(tmp_path),
            "--host",
            "0.0.0.0",
            "--port",
            str(free_port()),
            "--workers",
            "0",
        ),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "refusing to start" in out.stderr
    assert "icgd token create" in out.stderr
