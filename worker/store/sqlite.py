"""SQLite backend: one file, WAL journal, writers serialised by `BEGIN IMMEDIATE`."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from ._contract import StoreUnavailable
from ._sql import SqlJobStore
from ._sqlbase import _json_text, _Tx

__all__ = ["SQLiteJobStore"]

_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)
_MICROSECOND = timedelta(microseconds=1)


class SQLiteJobStore(SqlJobStore):
    """The job store in one SQLite file (times stored as integer µs since the epoch, UTC).

    `busy_timeout_s` is how long a writer waits for another writer before giving up.
    """

    _dialect = "sqlite"

    def __init__(self, path: str | Path, busy_timeout_s: float = 30.0) -> None:
        self._path = Path(path)
        if not self._path.is_absolute():
            raise StoreUnavailable(
                f"the SQLite path must be absolute, got {str(path)!r}:"
                " use sqlite:///absolute/path/to/jobs.db"
            )
        if not self._path.parent.is_dir():
            raise StoreUnavailable(
                f"the folder {str(self._path.parent)!r} of the SQLite database does not"
                " exist; create it first"
            )
        self._busy_timeout_s = float(busy_timeout_s)
        super().__init__()

    @property
    def path(self) -> Path:
        """The database file."""
        return self._path

    def __repr__(self) -> str:
        return f"SQLiteJobStore({str(self._path)!r})"

    def _connect(self) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(
                self._path,
                timeout=self._busy_timeout_s,
                isolation_level=None,  # we issue BEGIN / COMMIT ourselves
                check_same_thread=False,  # pooled: used by one thread at a time
            )
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode = WAL").fetchall()
            conn.execute(f"PRAGMA busy_timeout = {int(self._busy_timeout_s * 1000)}")
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA foreign_keys = ON")
        except sqlite3.Error as exc:
            raise StoreUnavailable(f"cannot open the SQLite database {self._path}: {exc}") from exc
        return conn

    def _disconnect(self, conn: sqlite3.Connection) -> None:
        with suppress(sqlite3.Error):
            conn.close()

    def _healthy(self, conn: sqlite3.Connection) -> bool:
        return not conn.in_transaction

    @contextmanager
    def _begin(self, conn: sqlite3.Connection, write: bool) -> Iterator[sqlite3.Cursor]:
        cursor = conn.cursor()
        cursor.execute("BEGIN IMMEDIATE" if write else "BEGIN")
        try:
            yield cursor
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        else:
            cursor.execute("COMMIT")
        finally:
            cursor.close()

    def _translate(self, sql: str) -> str:
        return sql

    def _enc_time(self, value: datetime | None) -> int | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"times must be timezone-aware (UTC), got naive {value!r}")
        return (value - _EPOCH) // _MICROSECOND

    def _dec_time(self, value: Any) -> datetime | None:
        return None if value is None else _EPOCH + int(value) * _MICROSECOND

    def _enc_json(self, field: str, value: object) -> str:
        return _json_text(field, value)

    def _dec_json(self, value: Any) -> Any:
        return json.loads(value)

    def _now(self, tx: _Tx) -> datetime:
        return datetime.now(UTC)

    def _unavailable_errors(self) -> tuple[type[BaseException], ...]:
        return (sqlite3.OperationalError,)  # locked past busy_timeout, I/O error, ...

    def _migration_lock(self, tx: _Tx) -> None:
        """`BEGIN IMMEDIATE` already holds the database's write lock."""
