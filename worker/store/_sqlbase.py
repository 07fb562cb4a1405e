"""The SQL store's shared part: connections, one transaction helper, migrations, checks.

Queries are written with `?` placeholders; a backend translates them.  Every state change
runs in a write transaction (`_tx(write=True)`) that first locks the row (SQLite: the whole
database through `BEGIN IMMEDIATE`; PostgreSQL: `SELECT ... FOR UPDATE`), checks the change in
Python so that a refusal can say exactly why, then updates.  The records (jobs, datasets,
uploads, tokens) each live in their own module over this base; `_sql.SqlJobStore` joins them.
"""

from __future__ import annotations

import enum
import json
import math
import os
import sqlite3
import threading
from abc import abstractmethod
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import datetime
from importlib import resources
from typing import Any

from ._contract import JobStore, StoreError, StoreUnavailable

__all__ = ["SqlBase"]

_MAX_IDLE_CONNECTIONS = 8
_MAX_PAGE = 1000


def _check_lease(lease_s: float) -> float:
    lease = float(lease_s)
    if not (math.isfinite(lease) and lease > 0):
        raise ValueError(f"lease_s must be a positive number of seconds, got {lease_s!r}")
    return lease


def _check_page(limit: int, offset: int) -> None:
    if not 0 <= int(limit) <= _MAX_PAGE:
        raise ValueError(f"limit must be between 0 and {_MAX_PAGE}, got {limit!r}")
    if int(offset) < 0:
        raise ValueError(f"offset must be >= 0, got {offset!r}")


def _check_text(field: str, value: object) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{field} must be a non-empty string, got {value!r}")
    return value


def _json_text(field: str, value: object) -> str:
    """Strict JSON (no NaN/Inf), so both backends store exactly the same document."""
    try:
        return json.dumps(value, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{field} must be JSON-serialisable without NaN/Inf: {exc}") from exc


def _choice(field: str, value: object, kind: type[enum.StrEnum]) -> str:
    """The enum value of `value`, or a ValueError listing the choices."""
    try:
        return kind(str(value)).value
    except ValueError:
        choices = ", ".join(member.value for member in kind)
        raise ValueError(f"{field} must be one of {choices}; got {value!r}") from None


def _split_sql_script(script: str) -> list[str]:
    """Split on `;` at statement ends (a `;` inside a literal does not end a statement)."""
    statements: list[str] = []
    current = ""
    for piece in script.split(";"):
        current += piece + ";"
        if sqlite3.complete_statement(current):
            text = "\n".join(
                line for line in current.splitlines() if not line.strip().startswith("--")
            ).strip()
            if text.strip(";").strip():
                statements.append(text)
            current = ""
    if current.strip(";").strip():
        statements.append(current.rstrip(";"))
    return statements


class _Tx:
    """A cursor inside one transaction, with the backend's placeholder translation."""

    def __init__(self, store: SqlBase, cursor: Any) -> None:
        self._store = store
        self._cursor = cursor

    def rows(self, sql: str, params: Sequence[Any] = ()) -> list[Mapping[str, Any]]:
        self._cursor.execute(self._store._translate(sql), tuple(params))
        return list(self._cursor.fetchall()) if self._cursor.description else []

    def one(self, sql: str, params: Sequence[Any] = ()) -> Mapping[str, Any] | None:
        found = self.rows(sql, params)
        return found[0] if found else None

    def run(self, sql: str, params: Sequence[Any] = ()) -> int:
        self._cursor.execute(self._store._translate(sql), tuple(params))
        return int(self._cursor.rowcount)

    def script(self, sql: str) -> None:
        for statement in _split_sql_script(sql):
            self._cursor.execute(statement)


class SqlBase(JobStore):
    """Connections, transactions and the schema of the SQL store; subclasses add the records
    (`_jobs`, `_datasets`, `_uploads`, `_tokens`) and the backends the hooks."""

    """Shared SQL implementation of `JobStore`; subclasses are the backends."""

    _dialect: str  # folder name under migrations/
    _for_update = ""
    _skip_locked = ""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._idle: list[Any] = []
        self._pid = os.getpid()
        self._closed = False
        try:
            self._migrate()
        except BaseException:
            self.close()
            raise

    # -- backend hooks ----------------------------------------------------------------
    @abstractmethod
    def _connect(self) -> Any:
        """A new connection (raise StoreUnavailable when impossible)."""

    @abstractmethod
    def _disconnect(self, conn: Any) -> None:
        """Close a connection, ignoring errors."""

    @abstractmethod
    def _healthy(self, conn: Any) -> bool:
        """Whether a connection can go back to the pool."""

    @abstractmethod
    @contextmanager
    def _begin(self, conn: Any, write: bool) -> Iterator[Any]:
        """A transaction on `conn`, committed on success, yielding a cursor."""

    @abstractmethod
    def _translate(self, sql: str) -> str:
        """Rewrite `?` placeholders into the driver's style."""

    @abstractmethod
    def _enc_time(self, value: datetime | None) -> Any:
        """A UTC datetime as the driver stores it."""

    @abstractmethod
    def _dec_time(self, value: Any) -> datetime | None:
        """A stored time as an aware UTC datetime."""

    def _need_time(self, value: Any) -> datetime:
        """A stored time of a NOT NULL column, as an aware UTC datetime."""
        decoded = self._dec_time(value)
        if decoded is None:
            raise StoreError("a required time column of the job database is empty")
        return decoded

    @abstractmethod
    def _enc_json(self, field: str, value: object) -> Any:
        """A JSON document as the driver stores it."""

    @abstractmethod
    def _dec_json(self, value: Any) -> Any:
        """A stored JSON document as Python objects."""

    @abstractmethod
    def _now(self, tx: _Tx) -> datetime:
        """The current UTC time as the database sees it (one clock for all workers)."""

    @abstractmethod
    def _unavailable_errors(self) -> tuple[type[BaseException], ...]:
        """Driver errors meaning the database is unreachable, busy or broken."""

    @abstractmethod
    def _migration_lock(self, tx: _Tx) -> None:
        """Serialise concurrent migrators (inside the migration transaction)."""

    # -- connections ------------------------------------------------------------------
    @contextmanager
    def _tx(self, write: bool) -> Iterator[_Tx]:
        conn = self._acquire()
        try:
            with self._begin(conn, write) as cursor:
                yield _Tx(self, cursor)
        except self._unavailable_errors() as exc:
            raise StoreUnavailable(f"the job database failed: {exc}") from exc
        finally:
            self._give_back(conn)

    def _acquire(self) -> Any:
        with self._lock:
            if self._closed:
                raise StoreError("the job store is closed")
            if os.getpid() != self._pid:  # forked: the parent's connections are not ours
                self._idle = []
                self._pid = os.getpid()
            if self._idle:
                return self._idle.pop()
        return self._connect()

    def _give_back(self, conn: Any) -> None:
        keep = self._healthy(conn)
        with self._lock:
            if keep and not self._closed and len(self._idle) < _MAX_IDLE_CONNECTIONS:
                self._idle.append(conn)
                return
        self._disconnect(conn)

    def close(self) -> None:
        with self._lock:
            idle, self._idle = self._idle, []
            self._closed = True
        for conn in idle:
            self._disconnect(conn)

    # -- schema -----------------------------------------------------------------------
    def _migrations(self) -> list[tuple[int, str, str]]:
        """(version, file name, SQL) for this backend, in order."""
        folder = resources.files("worker.store") / "migrations" / self._dialect
        found = []
        for entry in folder.iterdir():
            name = entry.name
            if name.endswith(".sql"):
                found.append((int(name.split("_", 1)[0]), name, entry.read_text("utf-8")))
        found.sort()
        versions = [v for v, _, _ in found]
        if versions != list(range(1, len(versions) + 1)):
            raise StoreError(f"migrations of {self._dialect} are not numbered 1..n: {versions}")
        return found

    def _migrate(self) -> None:
        migrations = self._migrations()
        latest = migrations[-1][0]
        with self._tx(write=True) as tx:
            self._migration_lock(tx)
            tx.run("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
            row = tx.one("SELECT MAX(version) AS v FROM schema_version")
            current = int(row["v"]) if row and row["v"] is not None else 0
            if current > latest:
                raise StoreUnavailable(
                    f"the database has schema version {current} but this software knows "
                    f"only up to {latest}; upgrade icgd on this host"
                )
            for version, _name, sql in migrations[current:]:
                tx.script(sql)
                tx.run("INSERT INTO schema_version (version) VALUES (?)", (version,))

    def schema_version(self) -> int:
        with self._tx(write=False) as tx:
            row = tx.one("SELECT MAX(version) AS v FROM schema_version")
        return int(row["v"]) if row and row["v"] is not None else 0

    def ping(self) -> None:
        try:
            with self._tx(write=False) as tx:
                tx.one("SELECT 1 AS one")
        except StoreError:
            raise
        except Exception as exc:
            raise StoreUnavailable(f"the job database does not answer: {exc}") from exc
