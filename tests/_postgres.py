"""A throw-away PostgreSQL server for tests: find the binaries, start, hand out databases, stop.

Usable from any conftest: `server = start_server()` ... `url = server.create_database()` ...
`server.stop()`.  As root (initdb refuses to run as root) the data folder belongs to an
unprivileged user and the server runs through `runuser -u USER --`.  The server listens on a
unix socket in its own temporary folder and on 127.0.0.1 with a free port; fsync is off,
the data folder is deleted on stop.

`ICGD_TEST_POSTGRES_URL` names an existing server instead (its role must be allowed to
CREATE DATABASE; every test database is dropped afterwards).
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import secrets
import shutil
import subprocess
import tempfile
import time
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from _serve import free_port

__all__ = [
    "ENV_URL",
    "PostgresServer",
    "PostgresUnavailable",
    "find_binaries",
    "server_for_tests",
    "start_server",
]

ENV_URL = "ICGD_TEST_POSTGRES_URL"
_UNPRIVILEGED_USERS = ("postgres", "nobody")
_FALLBACK_SYSTEM_USER = "icgd-test-pg"
_START_TIMEOUT_S = 60


class PostgresUnavailable(RuntimeError):
    """No PostgreSQL server can be started here (the message says why)."""


def find_binaries() -> Path | None:
    """The folder holding `initdb` and `pg_ctl`: PATH first, then /usr/lib/postgresql/*/bin."""
    on_path = shutil.which("initdb"), shutil.which("pg_ctl")
    if all(on_path):
        return Path(os.path.realpath(on_path[0])).parent
    candidates = sorted(
        glob.glob("/usr/lib/postgresql/*/bin"),
        key=lambda p: int(Path(p).parent.name) if Path(p).parent.name.isdigit() else 0,
    )
    for folder in reversed(candidates):
        if (Path(folder) / "initdb").exists() and (Path(folder) / "pg_ctl").exists():
            return Path(folder)
    return None


def _server_user() -> str | None:
    """The unprivileged user to run the server as when we are root, else None."""
    if os.geteuid() != 0:
        return None
    for name in _UNPRIVILEGED_USERS:
        with contextlib.suppress(KeyError):
            pwd.getpwnam(name)
            return name
    subprocess.run(
        ["useradd", "--system", "--no-create-home", _FALLBACK_SYSTEM_USER],
        check=True,
        capture_output=True,
    )
    return _FALLBACK_SYSTEM_USER


@dataclass
class PostgresServer:
    """A running server; `admin_url` connects to its `postgres` database as superuser."""

    admin_url: str
    base_dir: Path | None = None  # None: an external server we did not start
    bin_dir: Path | None = None
    run_as: str | None = None
    _databases: list[str] = field(default_factory=list)

    def _admin(self):  # a psycopg connection in autocommit mode
        import psycopg

        return psycopg.connect(self.admin_url, autocommit=True, connect_timeout=10)

    def create_database(self) -> str:
        """A new empty database; its URL."""
        name = "icgd_test_" + secrets.token_hex(6)
        with self._admin() as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        self._databases.append(name)
        parts = urllib.parse.urlsplit(self.admin_url)
        return urllib.parse.urlunsplit(parts._replace(path="/" + name))

    def drop_database(self, url: str) -> None:
        """Drop a database made by `create_database` (its connections are terminated)."""
        name = urllib.parse.urlsplit(url).path.lstrip("/")
        if name not in self._databases:
            raise ValueError(f"{name!r} was not created by this fixture")
        with self._admin() as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        self._databases.remove(name)

    def _pg_ctl(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        assert self.bin_dir is not None
        assert self.base_dir is not None
        cmd = [str(self.bin_dir / "pg_ctl"), "-D", str(self.base_dir / "data"), *args]
        if self.run_as is not None:
            cmd = ["runuser", "-u", self.run_as, "--", *cmd]
        return subprocess.run(cmd, check=check, capture_output=True, text=True, timeout=120)

    def stop(self) -> None:
        """Stop the server we started and delete its folder; drop our databases otherwise."""
        if self.base_dir is None:
            for url_name in list(self._databases):
                with contextlib.suppress(Exception), self._admin() as conn:
                    conn.execute(f'DROP DATABASE IF EXISTS "{url_name}" WITH (FORCE)')
            self._databases.clear()
            return
        self._pg_ctl("-m", "immediate", "stop", check=False)
        shutil.rmtree(self.base_dir, ignore_errors=True)


def _run(cmd: list[str], what: str) -> None:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    if done.returncode != 0:
        raise PostgresUnavailable(f"{what} failed ({done.returncode}): {done.stderr[-2000:]}")


def start_server() -> PostgresServer:
    """Start a throw-away server (or use `ICGD_TEST_POSTGRES_URL`); raise PostgresUnavailable."""
    external = os.environ.get(ENV_URL)
    if external:
        server = PostgresServer(admin_url=external)
        try:
            with server._admin():
                pass
        except Exception as exc:
            raise PostgresUnavailable(f"{ENV_URL}={external!r} does not answer: {exc}") from exc
        return server
    bin_dir = find_binaries()
    if bin_dir is None:
        raise PostgresUnavailable(
            "no PostgreSQL server binaries (initdb, pg_ctl) on PATH or under"
            f" /usr/lib/postgresql/*/bin; install PostgreSQL or set {ENV_URL}"
        )
    run_as = _server_user()
    base = Path(tempfile.mkdtemp(prefix="icgd-pg-"))
    prefix: list[str] = []
    if run_as is not None:
        shutil.chown(base, user=run_as)
        prefix = ["runuser", "-u", run_as, "--"]
    (base / "sock").mkdir()
    if run_as is not None:
        shutil.chown(base / "sock", user=run_as)
    user = "icgd"
    _run(
        [
            *prefix,
            str(bin_dir / "initdb"),
            "-D",
            str(base / "data"),
            "-U",
            user,
            "--auth=trust",
            "--encoding=UTF8",
            "--no-locale",
            "--no-sync",
        ],
        "initdb",
    )
    last_error = ""
    for _ in range(3):  # a free port can be taken between probing and binding
        port = free_port()
        server = PostgresServer(
            admin_url=f"postgresql://{user}@127.0.0.1:{port}/postgres",
            base_dir=base,
            bin_dir=bin_dir,
            run_as=run_as,
        )
        options = (
            f"-p {port} -h 127.0.0.1 -k {base / 'sock'} -F"
            " -c synchronous_commit=off -c full_page_writes=off -c max_connections=200"
        )
        done = server._pg_ctl(
            "-o",
            options,
            "-l",
            str(base / "server.log"),
            "-w",
            "-t",
            str(_START_TIMEOUT_S),
            "start",
            check=False,
        )
        if done.returncode == 0:
            deadline = time.monotonic() + _START_TIMEOUT_S
            while True:
                try:
                    with server._admin():
                        return server
                except Exception as exc:
                    if time.monotonic() > deadline:
                        last_error = str(exc)
                        break
                    time.sleep(0.2)
        log = base / "server.log"
        last_error = (log.read_text() if log.exists() else done.stderr)[-2000:] or last_error
    shutil.rmtree(base, ignore_errors=True)
    raise PostgresUnavailable(f"the PostgreSQL server did not start: {last_error}")


@contextlib.contextmanager
def server_for_tests() -> Iterator[PostgresServer]:
    """A started server for a fixture, stopped afterwards: the test is skipped where none can
    be started, and fails instead under CI (``CI=true``), which must test PostgreSQL."""
    import pytest

    try:
        server = start_server()
    except PostgresUnavailable as exc:
        if os.environ.get("CI") == "true":
            pytest.fail(f"PostgreSQL is required in CI: {exc}")
        pytest.skip(f"PostgreSQL not available: {exc}")
    try:
        yield server
    finally:
        server.stop()
