"""A real ``icgd serve`` for tests and benchmarks: a free loopback port, the subprocess, a
readiness wait on ``/readyz`` and a clean stop.

Usable from any test (``pythonpath = ["tests"]``)::

    with start_serve(tmp_path / "storage", workers=1) as server:
        httpx.get(server.url + "/v1/service-info")

The server's stdout and stderr go to files next to the storage folder
(``<storage>-serve.stdout`` / ``.stderr``), so a chatty server never blocks on a full pipe
and a failing test can show what it printed.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import httpx

__all__ = ["ServeNotReady", "ServeProcess", "free_port", "icgd_command", "start_serve"]

_LOOPBACK = "127.0.0.1"
_POLL_S = 0.1


class ServeNotReady(RuntimeError):
    """``icgd serve`` exited or did not answer ``/readyz`` in time (the message holds its
    stderr)."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((_LOOPBACK, 0))
        return int(sock.getsockname()[1])


def icgd_command(*args: str) -> list[str]:
    """The argv that runs the ``icgd`` CLI with ``args`` under this interpreter."""
    return [sys.executable, "-m", "icgd", *args]


@dataclass
class ServeProcess:
    """A running ``icgd serve`` subprocess; a context manager that stops it on exit."""

    url: str
    storage: Path
    proc: subprocess.Popen
    stdout_path: Path
    stderr_path: Path

    def stderr(self) -> str:
        """What the server wrote to stderr so far (its log and messages)."""
        return _read(self.stderr_path)

    def output(self) -> str:
        """stderr, then stdout when the server (or a job process) printed anything there."""
        out = _read(self.stdout_path)
        return self.stderr() + (f"\n--- stdout ---\n{out}" if out else "")

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout_s``; the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        return self.proc.returncode

    def __enter__(self) -> ServeProcess:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def start_serve(
    storage: Path,
    *extra_args: str,
    workers: int = 1,
    env: Mapping[str, str] | None = None,
    ready_timeout_s: float = 60.0,
) -> ServeProcess:
    """Start ``icgd serve --storage storage --port <free> --workers N --log-level warning
    [extra_args]`` and wait until ``GET /readyz`` answers 200.

    ``env`` is added to this process's environment (less ``ICGD_TOKEN``, which only clients
    read); raise ServeNotReady, after killing the server, when it exits first or is not
    ready within ``ready_timeout_s`` seconds.
    """
    port = free_port()
    storage.parent.mkdir(parents=True, exist_ok=True)
    stdout_path = storage.parent / f"{storage.name}-serve.stdout"
    stderr_path = storage.parent / f"{storage.name}-serve.stderr"
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    full_env.pop("ICGD_TOKEN", None)
    argv = icgd_command(
        "serve",
        "--storage",
        str(storage),
        "--port",
        str(port),
        "--workers",
        str(workers),
        "--log-level",
        "warning",
        *extra_args,
    )
    with stdout_path.open("wb") as out, stderr_path.open("wb") as err:
        proc = subprocess.Popen(argv, stdout=out, stderr=err, env=full_env)
    server = ServeProcess(f"http://{_LOOPBACK}:{port}", storage, proc, stdout_path, stderr_path)
    _wait_ready(server, ready_timeout_s)
    return server


def _wait_ready(server: ServeProcess, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        if server.proc.poll() is not None:
            raise ServeNotReady(
                f"icgd serve exited with status {server.proc.returncode} before /readyz answered"
                f" 200:\n{server.output()}"
            )
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(server.url + "/readyz", timeout=2.0).status_code == 200:
                return
        if time.monotonic() > deadline:
            server.stop(timeout_s=5.0)
            raise ServeNotReady(
                f"icgd serve at {server.url} did not answer 200 on /readyz within {timeout_s} s"
                f" (raise ready_timeout_s if the machine is that slow):\n{server.output()}"
            )
        time.sleep(_POLL_S)


def _read(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return ""
