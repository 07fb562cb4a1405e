"""Fixtures of the worker tests: a job store on each backend, a real PostgreSQL server."""

from __future__ import annotations

import sqlite3
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from worker.store import JobStore, open_store

_TESTS = str(Path(__file__).resolve().parents[1])
if _TESTS not in sys.path:
    sys.path.insert(0, _TESTS)

from _postgres import PostgresServer, server_for_tests  # noqa: E402

BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    """A throw-away PostgreSQL server for the whole session (skipped if none; fails in CI)."""
    with server_for_tests() as server:
        yield server


@pytest.fixture
def sqlite_db(tmp_path: Path) -> Iterator[tuple[str, JobStore]]:
    """A new SQLite job store: its URL and an open connection (closed afterwards)."""
    url = f"sqlite://{tmp_path / 'jobs.db'}"
    store = open_store(url)
    yield url, store
    store.close()


@pytest.fixture(params=BACKENDS)
def store_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """The URL of a new, empty store database on each backend (nothing opened yet)."""
    if request.param == "sqlite":
        yield f"sqlite://{tmp_path / 'jobs.db'}"
    elif request.param == "postgres":
        server: PostgresServer = request.getfixturevalue("postgres_server")
        url = server.create_database()
        yield url
        server.drop_database(url)
    else:
        raise AssertionError(request.param)


@pytest.fixture
def store(store_url: str) -> Iterator[JobStore]:
    """An open, migrated store on each backend."""
    opened = open_store(store_url)
    yield opened
    opened.close()


def _raw(url: str, sql: str, params: tuple[Any, ...] = (), script: bool = False) -> list[tuple]:
    """Run SQL on the store's database directly, bypassing the store."""
    if url.startswith("sqlite://"):
        conn = sqlite3.connect(url[len("sqlite://") :], isolation_level=None)
        try:
            if script:
                conn.executescript(sql)
                return []
            return conn.execute(sql, params).fetchall()
        finally:
            conn.close()
    import psycopg

    with psycopg.connect(url, autocommit=True) as conn:
        cur = conn.execute(sql.replace("?", "%s") if params else sql, params or None)
        return cur.fetchall() if cur.description else []


@pytest.fixture
def raw_sql() -> Callable[..., list[tuple]]:
    """`raw_sql(url, sql, params=(), script=False)`: direct SQL, `?` placeholders."""
    return _raw


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory: pytest.TempPathFactory):
    """An 8×8-scan, 32-px simulated dataset with a known compression, as HDF5 on disk."""
    from _jobkit import make_tiny_data

    return make_tiny_data(tmp_path_factory.mktemp("data") / "tiny.h5")
