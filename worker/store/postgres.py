"""PostgreSQL backend: several hosts share one queue; claims use `FOR UPDATE SKIP LOCKED`.

The driver (psycopg 3) is imported only when a PostgreSQL store is opened, so the
SQLite-only install does not need it.  Times come from the server's clock, so that workers
on several hosts agree on when a lease expires.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from datetime import UTC, datetime
from typing import Any

from ._contract import StoreUnavailable
from ._sql import SqlJobStore
from ._sqlbase import _json_text, _Tx

__all__ = ["PostgresJobStore"]

_MIGRATION_LOCK_KEY = 0x1C6D_0001  # pg_advisory_xact_lock key of icgd's schema migrations


def _psycopg() -> Any:
    try:
        import psycopg
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise StoreUnavailable(
            "a postgresql:// job store needs the psycopg driver: pip install 'icgd[postgres]'"
        ) from exc
    return psycopg


class PostgresJobStore(SqlJobStore):
    """The job store in a PostgreSQL database given by a libpq URL."""

    _dialect = "postgres"
    _for_update = " FOR UPDATE"
    _skip_locked = " FOR UPDATE SKIP LOCKED"

    def __init__(self, url: str, connect_timeout_s: float = 10.0) -> None:
        self._url = url
        self._connect_timeout_s = connect_timeout_s
        self._driver = _psycopg()
        super().__init__()

    def __repr__(self) -> str:
        return "PostgresJobStore(<url>)"  # the URL may carry a password

    def _connect(self) -> Any:
        from psycopg.rows import dict_row

        try:
            conn = self._driver.connect(
                self._url,
                autocommit=True,  # transactions are explicit: conn.transaction()
                row_factory=dict_row,
                connect_timeout=max(1, round(self._connect_timeout_s)),
            )
            conn.execute("SET TIME ZONE 'UTC'")
        except self._driver.Error as exc:
            raise StoreUnavailable(f"cannot connect to the PostgreSQL job store: {exc}") from exc
        return conn

    def _disconnect(self, conn: Any) -> None:
        with suppress(self._driver.Error):
            conn.close()

    def _healthy(self, conn: Any) -> bool:
        from psycopg.pq import TransactionStatus

        return (
            not conn.closed
            and not conn.broken
            and conn.info.transaction_status == TransactionStatus.IDLE
        )

    @contextmanager
    def _begin(self, conn: Any, write: bool) -> Iterator[Any]:
        with conn.transaction(), conn.cursor() as cursor:
            yield cursor

    def _translate(self, sql: str) -> str:
        return sql.replace("?", "%s")

    def _enc_time(self, value: datetime | None) -> datetime | None:
        if value is not None and value.tzinfo is None:
            raise ValueError(f"times must be timezone-aware (UTC), got naive {value!r}")
        return value

    def _dec_time(self, value: Any) -> datetime | None:
        return None if value is None else value.astimezone(UTC)

    def _enc_json(self, field: str, value: object) -> Any:
        from psycopg.types.json import Jsonb

        text = _json_text(field, value)  # validates: strict JSON, no NaN
        return Jsonb(value, dumps=lambda _obj: text)

    def _dec_json(self, value: Any) -> Any:
        return json.loads(value) if isinstance(value, str | bytes) else value

    def _now(self, tx: _Tx) -> datetime:
        row = tx.one("SELECT now() AS now")
        assert row is not None
        now: datetime = row["now"]
        return now.astimezone(UTC)

    def _unavailable_errors(self) -> tuple[type[BaseException], ...]:
        return (self._driver.OperationalError,)  # connection lost, server shutting down

    def _migration_lock(self, tx: _Tx) -> None:
        tx.one("SELECT pg_advisory_xact_lock(?)", (_MIGRATION_LOCK_KEY,))
