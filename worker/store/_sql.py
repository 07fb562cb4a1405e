"""The contract implemented once in SQL; the backends supply connections and encodings.

Queries are written with `?` placeholders; a backend translates them.  Every state change
runs in a write transaction that first locks the row (SQLite: the whole database through
`BEGIN IMMEDIATE`; PostgreSQL: `SELECT ... FOR UPDATE`), checks the transition in Python so
that a refusal can say exactly why, then updates.  The claim is one `UPDATE ... WHERE id =
(SELECT ... LIMIT 1) RETURNING *` statement.
"""

from __future__ import annotations

import enum
import hashlib
import json
import math
import os
import secrets
import sqlite3
import threading
import uuid
from abc import abstractmethod
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import datetime, timedelta
from importlib import resources
from typing import Any

from ._contract import (
    Dataset,
    DatasetStatus,
    ErrorKind,
    Heartbeat,
    IllegalTransition,
    Job,
    JobError,
    JobStatus,
    JobStore,
    NotFound,
    StoreError,
    StoreUnavailable,
    TokenInfo,
    TokenStatus,
    Upload,
)

__all__ = ["SqlJobStore"]

_MAX_IDLE_CONNECTIONS = 8
_MAX_PAGE = 1000
_TOKEN_PREFIX = "icgd_"
_TOKEN_ID_DIGITS = 12  # a token's id: this many hex digits of its sha256 (migration 0003)
_WORKER_LOST_DETAIL = (
    "the worker running this job stopped renewing its lease on its last allowed attempt "
    "({attempt} of {max_attempts}); it was probably killed or ran out of memory. "
    "Submit the job again, with a smaller dataset or a larger worker if it keeps happening."
)
_LAST_ATTEMPT_DETAIL = "{reason}; this was the last allowed attempt ({attempt} of {max_attempts})"
_REQUEUED_MESSAGE = "attempt {attempt} of {max_attempts} was lost ({reason}); queued to run again"


def _initial_progress() -> dict[str, Any]:
    return {"progress": 0.0, "stage": None, "stages": [], "message": None, "eta_s": None}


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
        return kind(value).value
    except ValueError:
        choices = ", ".join(member.value for member in kind)
        raise ValueError(f"{field} must be one of {choices}; got {value!r}") from None


def _token_hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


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

    def __init__(self, store: SqlJobStore, cursor: Any) -> None:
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


class SqlJobStore(JobStore):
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

    # -- row decoding -----------------------------------------------------------------
    def _job(self, row: Mapping[str, Any]) -> Job:
        kind = row["error_kind"]
        return Job(
            id=row["id"],
            owner=row["owner"],
            dataset_id=row["dataset_id"],
            status=JobStatus(row["status"]),
            config=self._dec_json(row["config"]),
            labels=self._dec_json(row["labels"]),
            progress=self._dec_json(row["progress"]),
            attempt=int(row["attempt"]),
            max_attempts=int(row["max_attempts"]),
            worker_id=row["worker_id"],
            lease_expires=self._dec_time(row["lease_expires"]),
            cancel_requested=bool(row["cancel_requested"]),
            error=None if kind is None else JobError(ErrorKind(kind), row["error_detail"] or ""),
            result_path=row["result_path"],
            created=self._dec_time(row["created"]),
            started=self._dec_time(row["started"]),
            updated=self._dec_time(row["updated"]),
            finished=self._dec_time(row["finished"]),
        )

    def _dataset(self, row: Mapping[str, Any]) -> Dataset:
        info = row["info"]
        return Dataset(
            id=row["id"],
            owner=row["owner"],
            name=row["name"],
            files=self._dec_json(row["files"]),
            metadata=self._dec_json(row["metadata"]),
            status=DatasetStatus(row["status"]),
            info=None if info is None else self._dec_json(info),
            reason=row["reason"],
            created=self._dec_time(row["created"]),
            updated=self._dec_time(row["updated"]),
        )

    def _upload(self, row: Mapping[str, Any]) -> Upload:
        return Upload(
            id=row["id"],
            dataset_id=row["dataset_id"],
            file_name=row["file_name"],
            length=int(row["length"]),
            sha256=row["sha256"],
            path=row["path"],
            offset=int(row["upload_offset"]),
            expires=self._dec_time(row["expires"]),
            created=self._dec_time(row["created"]),
            updated=self._dec_time(row["updated"]),
            completed=self._dec_time(row["completed"]),
        )

    # -- jobs -------------------------------------------------------------------------
    def create_job(
        self,
        owner: str,
        dataset_id: str,
        config: dict[str, Any],
        labels: dict[str, Any] | None = None,
        max_attempts: int = 3,
    ) -> Job:
        _check_text("owner", owner)
        if not isinstance(config, dict):
            raise ValueError(f"config must be a dict, got {type(config).__name__}")
        labels = {} if labels is None else labels
        if not isinstance(labels, dict):
            raise ValueError(f"labels must be a dict, got {type(labels).__name__}")
        if isinstance(max_attempts, bool) or not isinstance(max_attempts, int) or max_attempts < 1:
            raise ValueError(f"max_attempts must be an integer >= 1, got {max_attempts!r}")
        with self._tx(write=True) as tx:
            if (
                tx.one("SELECT id FROM datasets WHERE id = ? AND owner = ?", (dataset_id, owner))
                is None
            ):
                raise NotFound(f"dataset {dataset_id!r} does not exist (for owner {owner!r})")
            now = self._enc_time(self._now(tx))
            row = tx.one(
                "INSERT INTO jobs (id, owner, dataset_id, status, config, labels, progress,"
                " attempt, max_attempts, cancel_requested, created, updated)"
                " VALUES (?, ?, ?, 'queued', ?, ?, ?, 0, ?, ?, ?, ?) RETURNING *",
                (
                    str(uuid.uuid4()),
                    owner,
                    dataset_id,
                    self._enc_json("config", config),
                    self._enc_json("labels", labels),
                    self._enc_json("progress", _initial_progress()),
                    max_attempts,
                    False,
                    now,
                    now,
                ),
            )
        assert row is not None
        return self._job(row)

    def get_job(self, job_id: str, owner: str | None = None) -> Job | None:
        with self._tx(write=False) as tx:
            row = tx.one("SELECT * FROM jobs WHERE id = ?", (job_id,))
        if row is None or (owner is not None and row["owner"] != owner):
            return None
        return self._job(row)

    @staticmethod
    def _job_filter(owner: str | None, status: JobStatus | str | None) -> tuple[str, list[Any]]:
        clauses, params = [], []
        if owner is not None:
            clauses.append("owner = ?")
            params.append(owner)
        if status is not None:
            clauses.append("status = ?")
            params.append(_choice("status", status, JobStatus))
        return (" WHERE " + " AND ".join(clauses)) if clauses else "", params

    def list_jobs(
        self,
        owner: str | None = None,
        status: JobStatus | str | None = None,
        limit: int = 50,
        offset: int = 0,
    ) -> list[Job]:
        _check_page(limit, offset)
        where, params = self._job_filter(owner, status)
        with self._tx(write=False) as tx:
            rows = tx.rows(
                f"SELECT * FROM jobs{where} ORDER BY seq DESC LIMIT ? OFFSET ?",
                [*params, int(limit), int(offset)],
            )
        return [self._job(r) for r in rows]

    def count_jobs(self, owner: str | None = None, status: JobStatus | str | None = None) -> int:
        where, params = self._job_filter(owner, status)
        with self._tx(write=False) as tx:
            row = tx.one(f"SELECT COUNT(*) AS n FROM jobs{where}", params)
        return int(row["n"]) if row else 0

    def _reclaim(self, tx: _Tx, now: datetime) -> list[str]:
        """Settle every running job whose lease expired before `now`.

        Rows another transaction holds are skipped (PostgreSQL), so concurrent sweeps never
        wait on each other; the next sweep takes what this one skipped.
        """
        t = self._enc_time(now)
        expired = tx.rows(
            "SELECT id, attempt, max_attempts, cancel_requested FROM jobs"
            " WHERE status = 'running' AND lease_expires < ?"
            f" ORDER BY seq{self._skip_locked}",
            (t,),
        )
        for r in expired:
            if r["cancel_requested"]:
                tx.run(
                    "UPDATE jobs SET status = 'cancelled', lease_expires = NULL,"
                    " finished = ?, updated = ? WHERE id = ?",
                    (t, t, r["id"]),
                )
            elif int(r["attempt"]) >= int(r["max_attempts"]):
                detail = _WORKER_LOST_DETAIL.format(
                    attempt=r["attempt"], max_attempts=r["max_attempts"]
                )
                tx.run(
                    "UPDATE jobs SET status = 'failed', error_kind = 'worker_lost',"
                    " error_detail = ?, lease_expires = NULL, finished = ?, updated = ?"
                    " WHERE id = ?",
                    (detail, t, t, r["id"]),
                )
            else:
                tx.run(
                    "UPDATE jobs SET status = 'queued', worker_id = NULL,"
                    " lease_expires = NULL, updated = ? WHERE id = ?",
                    (t, r["id"]),
                )
        return [r["id"] for r in expired]

    def reclaim_expired(self) -> list[str]:
        with self._tx(write=True) as tx:
            return self._reclaim(tx, self._now(tx))

    def claim(self, worker_id: str, lease_s: float) -> Job | None:
        _check_text("worker_id", worker_id)
        lease = _check_lease(lease_s)
        with self._tx(write=True) as tx:
            now = self._now(tx)
            self._reclaim(tx, now)
            t = self._enc_time(now)
            row = tx.one(
                "UPDATE jobs SET status = 'running', worker_id = ?, lease_expires = ?,"
                " attempt = attempt + 1, started = COALESCE(started, ?), updated = ?"
                " WHERE id = (SELECT id FROM jobs WHERE status = 'queued'"
                f" ORDER BY seq LIMIT 1{self._skip_locked}) RETURNING *",
                (worker_id, self._enc_time(now + timedelta(seconds=lease)), t, t),
            )
        return None if row is None else self._job(row)

    def _locked_job(self, tx: _Tx, job_id: str) -> Mapping[str, Any]:
        row = tx.one("SELECT * FROM jobs WHERE id = ?" + self._for_update, (job_id,))
        if row is None:
            raise NotFound(f"job {job_id!r} does not exist")
        return row

    @staticmethod
    def _require_holder(row: Mapping[str, Any], worker_id: str, action: str) -> None:
        if row["status"] != JobStatus.RUNNING:
            raise IllegalTransition(
                f"cannot {action} job {row['id']}: it is {row['status']}, not running"
            )
        if row["worker_id"] != worker_id:
            raise IllegalTransition(
                f"cannot {action} job {row['id']}: it is held by worker {row['worker_id']!r},"
                f" not {worker_id!r} (the lease was lost)"
            )

    def heartbeat(
        self,
        job_id: str,
        worker_id: str,
        lease_s: float,
        progress: dict[str, Any] | None = None,
    ) -> Heartbeat:
        lease = _check_lease(lease_s)
        if progress is not None and not isinstance(progress, dict):
            raise ValueError(f"progress must be a dict, got {type(progress).__name__}")
        encoded = None if progress is None else self._enc_json("progress", progress)
        with self._tx(write=True) as tx:
            row = self._locked_job(tx, job_id)
            cancel = bool(row["cancel_requested"])
            if row["status"] != JobStatus.RUNNING or row["worker_id"] != worker_id:
                return Heartbeat(lease_held=False, cancel_requested=cancel)
            now = self._now(tx)
            sets = "lease_expires = ?, updated = ?"
            params: list[Any] = [
                self._enc_time(now + timedelta(seconds=lease)),
                self._enc_time(now),
            ]
            if encoded is not None:
                sets += ", progress = ?"
                params.append(encoded)
            tx.run(f"UPDATE jobs SET {sets} WHERE id = ?", [*params, job_id])
        return Heartbeat(lease_held=True, cancel_requested=cancel)

    def _end(
        self,
        job_id: str,
        worker_id: str,
        action: str,
        status: JobStatus,
        extra: Mapping[str, Any],
        require_cancel: bool = False,
    ) -> Job:
        with self._tx(write=True) as tx:
            row = self._locked_job(tx, job_id)
            self._require_holder(row, worker_id, action)
            if require_cancel and not row["cancel_requested"]:
                raise IllegalTransition(
                    f"cannot {action} job {job_id}: no cancellation was requested"
                )
            t = self._enc_time(self._now(tx))
            fields = {
                "status": status.value,
                "lease_expires": None,
                "finished": t,
                "updated": t,
                **extra,
            }
            sets = ", ".join(f"{name} = ?" for name in fields)
            out = tx.one(
                f"UPDATE jobs SET {sets} WHERE id = ? RETURNING *", [*fields.values(), job_id]
            )
        assert out is not None
        return self._job(out)

    def finish(self, job_id: str, worker_id: str, result_path: str) -> Job:
        _check_text("result_path", result_path)
        return self._end(
            job_id, worker_id, "finish", JobStatus.SUCCEEDED, {"result_path": result_path}
        )

    def fail(self, job_id: str, worker_id: str, kind: ErrorKind | str, detail: str) -> Job:
        error_kind = ErrorKind(_choice("kind", kind, ErrorKind))
        return self._end(
            job_id,
            worker_id,
            "fail",
            JobStatus.FAILED,
            {"error_kind": error_kind.value, "error_detail": str(detail)},
        )

    def mark_cancelled(self, job_id: str, worker_id: str, result_path: str | None = None) -> Job:
        return self._end(
            job_id,
            worker_id,
            "mark cancelled",
            JobStatus.CANCELLED,
            {"result_path": result_path},
            require_cancel=True,
        )

    def release(self, job_id: str, worker_id: str) -> Job:
        with self._tx(write=True) as tx:
            row = self._locked_job(tx, job_id)
            self._require_holder(row, worker_id, "release")
            t = self._enc_time(self._now(tx))
            if row["cancel_requested"]:
                sql = (
                    "UPDATE jobs SET status = 'cancelled', lease_expires = NULL,"
                    " finished = ?, updated = ? WHERE id = ? RETURNING *"
                )
                out = tx.one(sql, (t, t, job_id))
            else:
                sql = (
                    "UPDATE jobs SET status = 'queued', worker_id = NULL,"
                    " lease_expires = NULL, attempt = attempt - 1, updated = ?"
                    " WHERE id = ? RETURNING *"
                )
                out = tx.one(sql, (t, job_id))
        assert out is not None
        return self._job(out)

    def requeue(self, job_id: str, worker_id: str, reason: str) -> Job:
        reason = _check_text("reason", reason)
        with self._tx(write=True) as tx:
            row = self._locked_job(tx, job_id)
            self._require_holder(row, worker_id, "requeue")
            t = self._enc_time(self._now(tx))
            attempt, most = int(row["attempt"]), int(row["max_attempts"])
            if row["cancel_requested"]:
                out = tx.one(
                    "UPDATE jobs SET status = 'cancelled', lease_expires = NULL,"
                    " finished = ?, updated = ? WHERE id = ? RETURNING *",
                    (t, t, job_id),
                )
            elif attempt >= most:
                detail = _LAST_ATTEMPT_DETAIL.format(
                    reason=reason, attempt=attempt, max_attempts=most
                )
                out = tx.one(
                    "UPDATE jobs SET status = 'failed', error_kind = 'worker_lost',"
                    " error_detail = ?, lease_expires = NULL, finished = ?, updated = ?"
                    " WHERE id = ? RETURNING *",
                    (detail, t, t, job_id),
                )
            else:
                progress = dict(self._dec_json(row["progress"]) or {})
                progress["message"] = _REQUEUED_MESSAGE.format(
                    reason=reason, attempt=attempt, max_attempts=most
                )
                out = tx.one(
                    "UPDATE jobs SET status = 'queued', worker_id = NULL,"
                    " lease_expires = NULL, progress = ?, updated = ? WHERE id = ? RETURNING *",
                    (self._enc_json("progress", progress), t, job_id),
                )
        assert out is not None
        return self._job(out)

    def request_cancel(self, job_id: str) -> Job:
        with self._tx(write=True) as tx:
            row = self._locked_job(tx, job_id)
            status = JobStatus(row["status"])
            t = self._enc_time(self._now(tx))
            if status is JobStatus.QUEUED:
                row = tx.one(
                    "UPDATE jobs SET status = 'cancelled', cancel_requested = ?, finished = ?,"
                    " updated = ? WHERE id = ? RETURNING *",
                    (True, t, t, job_id),
                )
            elif status is JobStatus.RUNNING:
                if not row["cancel_requested"]:
                    row = tx.one(
                        "UPDATE jobs SET cancel_requested = ?, updated = ? WHERE id = ?"
                        " RETURNING *",
                        (True, t, job_id),
                    )
            elif status is JobStatus.CANCELLED:
                pass
            elif status in (JobStatus.SUCCEEDED, JobStatus.FAILED):
                raise IllegalTransition(f"cannot cancel job {job_id}: it already {status}")
            else:
                raise AssertionError(f"unhandled job status {status!r}")
        assert row is not None
        return self._job(row)

    def delete_job(self, job_id: str) -> Job:
        with self._tx(write=True) as tx:
            row = self._locked_job(tx, job_id)
            if row["status"] == JobStatus.RUNNING:
                raise IllegalTransition(
                    f"cannot delete job {job_id} while it is running; cancel it first"
                )
            tx.run("DELETE FROM jobs WHERE id = ?", (job_id,))
        return self._job(row)

    # -- datasets ---------------------------------------------------------------------
    def create_dataset(
        self,
        owner: str,
        name: str,
        files: list[dict[str, Any]],
        metadata: dict[str, Any] | None = None,
    ) -> Dataset:
        _check_text("owner", owner)
        _check_text("name", name)
        if not isinstance(files, list) or not all(isinstance(f, dict) for f in files):
            raise ValueError("files must be a list of {name, size, sha256} dicts")
        metadata = {} if metadata is None else metadata
        if not isinstance(metadata, dict):
            raise ValueError(f"metadata must be a dict, got {type(metadata).__name__}")
        with self._tx(write=True) as tx:
            t = self._enc_time(self._now(tx))
            row = tx.one(
                "INSERT INTO datasets (id, owner, name, files, metadata, status, created,"
                " updated) VALUES (?, ?, ?, ?, ?, 'uploading', ?, ?) RETURNING *",
                (
                    str(uuid.uuid4()),
                    owner,
                    name,
                    self._enc_json("files", files),
                    self._enc_json("metadata", metadata),
                    t,
                    t,
                ),
            )
        assert row is not None
        return self._dataset(row)

    def get_dataset(self, dataset_id: str, owner: str | None = None) -> Dataset | None:
        with self._tx(write=False) as tx:
            row = tx.one("SELECT * FROM datasets WHERE id = ?", (dataset_id,))
        if row is None or (owner is not None and row["owner"] != owner):
            return None
        return self._dataset(row)

    def list_datasets(
        self,
        owner: str | None = None,
        status: DatasetStatus | str | None = None,
        limit: int = 50,
        offset: int = 0,
    ) -> list[Dataset]:
        _check_page(limit, offset)
        clauses, params = [], []
        if owner is not None:
            clauses.append("owner = ?")
            params.append(owner)
        if status is not None:
            clauses.append("status = ?")
            params.append(_choice("status", status, DatasetStatus))
        where = (" WHERE " + " AND ".join(clauses)) if clauses else ""
        with self._tx(write=False) as tx:
            rows = tx.rows(
                f"SELECT * FROM datasets{where} ORDER BY seq DESC LIMIT ? OFFSET ?",
                [*params, int(limit), int(offset)],
            )
        return [self._dataset(r) for r in rows]

    def update_dataset(
        self,
        dataset_id: str,
        status: DatasetStatus | str,
        info: dict[str, Any] | None = None,
        reason: str | None = None,
    ) -> Dataset:
        new = DatasetStatus(_choice("status", status, DatasetStatus))
        if new is DatasetStatus.INVALID and not reason:
            raise ValueError("an invalid dataset needs a reason saying what is wrong")
        with self._tx(write=True) as tx:
            t = self._enc_time(self._now(tx))
            row = tx.one(
                "UPDATE datasets SET status = ?, info = ?, reason = ?, updated = ?"
                " WHERE id = ? RETURNING *",
                (
                    new.value,
                    None if info is None else self._enc_json("info", info),
                    reason,
                    t,
                    dataset_id,
                ),
            )
        if row is None:
            raise NotFound(f"dataset {dataset_id!r} does not exist")
        return self._dataset(row)

    def delete_dataset(self, dataset_id: str) -> Dataset:
        with self._tx(write=True) as tx:
            row = tx.one("SELECT * FROM datasets WHERE id = ?" + self._for_update, (dataset_id,))
            if row is None:
                raise NotFound(f"dataset {dataset_id!r} does not exist")
            busy = tx.one(
                "SELECT id FROM jobs WHERE dataset_id = ? AND status IN ('queued', 'running')"
                " LIMIT 1",
                (dataset_id,),
            )
            if busy is not None:
                raise IllegalTransition(
                    f"cannot delete dataset {dataset_id}: job {busy['id']} still uses it;"
                    " cancel the job first"
                )
            tx.run("DELETE FROM uploads WHERE dataset_id = ?", (dataset_id,))
            tx.run("DELETE FROM datasets WHERE id = ?", (dataset_id,))
        return self._dataset(row)

    # -- uploads ----------------------------------------------------------------------
    def create_upload(
        self,
        dataset_id: str,
        file_name: str,
        length: int,
        sha256: str | None,
        path: str,
        expires: datetime | None,
    ) -> Upload:
        _check_text("file_name", file_name)
        _check_text("path", path)
        if isinstance(length, bool) or not isinstance(length, int) or length < 0:
            raise ValueError(f"length must be an integer >= 0 bytes, got {length!r}")
        with self._tx(write=True) as tx:
            if tx.one("SELECT id FROM datasets WHERE id = ?", (dataset_id,)) is None:
                raise NotFound(f"dataset {dataset_id!r} does not exist")
            t = self._enc_time(self._now(tx))
            row = tx.one(
                "INSERT INTO uploads (id, dataset_id, file_name, length, sha256, path,"
                " upload_offset, expires, created, updated)"
                " VALUES (?, ?, ?, ?, ?, ?, 0, ?, ?, ?) RETURNING *",
                (
                    secrets.token_hex(16),
                    dataset_id,
                    file_name,
                    length,
                    sha256,
                    path,
                    self._enc_time(expires),
                    t,
                    t,
                ),
            )
        assert row is not None
        return self._upload(row)

    def get_upload(self, upload_id: str) -> Upload | None:
        with self._tx(write=False) as tx:
            row = tx.one("SELECT * FROM uploads WHERE id = ?", (upload_id,))
        return None if row is None else self._upload(row)

    def list_uploads(self, dataset_id: str) -> list[Upload]:
        with self._tx(write=False) as tx:
            rows = tx.rows("SELECT * FROM uploads WHERE dataset_id = ? ORDER BY seq", (dataset_id,))
        return [self._upload(r) for r in rows]

    def advance_upload(self, upload_id: str, expected_offset: int, new_offset: int) -> bool:
        if not 0 <= int(expected_offset) <= int(new_offset):
            raise ValueError(
                f"new_offset ({new_offset}) must be >= expected_offset ({expected_offset}) >= 0"
            )
        with self._tx(write=True) as tx:
            row = tx.one("SELECT * FROM uploads WHERE id = ?" + self._for_update, (upload_id,))
            if row is None:
                raise NotFound(f"upload {upload_id!r} does not exist")
            if int(new_offset) > int(row["length"]):
                raise ValueError(
                    f"new_offset {new_offset} is beyond the declared length {row['length']}"
                    f" of upload {upload_id}"
                )
            if row["completed"] is not None or int(row["upload_offset"]) != int(expected_offset):
                return False
            t = self._enc_time(self._now(tx))
            tx.run(
                "UPDATE uploads SET upload_offset = ?, updated = ? WHERE id = ?",
                (int(new_offset), t, upload_id),
            )
        return True

    def complete_upload(self, upload_id: str) -> Upload:
        with self._tx(write=True) as tx:
            row = tx.one("SELECT * FROM uploads WHERE id = ?" + self._for_update, (upload_id,))
            if row is None:
                raise NotFound(f"upload {upload_id!r} does not exist")
            if row["completed"] is not None:
                return self._upload(row)
            if int(row["upload_offset"]) != int(row["length"]):
                raise IllegalTransition(
                    f"cannot complete upload {upload_id}: {row['upload_offset']} of"
                    f" {row['length']} bytes received"
                )
            t = self._enc_time(self._now(tx))
            out = tx.one(
                "UPDATE uploads SET completed = ?, updated = ? WHERE id = ? RETURNING *",
                (t, t, upload_id),
            )
        assert out is not None
        return self._upload(out)

    def delete_upload(self, upload_id: str) -> None:
        with self._tx(write=True) as tx:
            if tx.run("DELETE FROM uploads WHERE id = ?", (upload_id,)) == 0:
                raise NotFound(f"upload {upload_id!r} does not exist")

    def expired_uploads(self, now: datetime) -> list[Upload]:
        if now.tzinfo is None:
            raise ValueError("now must be a timezone-aware datetime (UTC)")
        with self._tx(write=False) as tx:
            rows = tx.rows(
                "SELECT * FROM uploads WHERE completed IS NULL AND expires IS NOT NULL"
                " AND expires < ? ORDER BY seq",
                (self._enc_time(now),),
            )
        return [self._upload(r) for r in rows]

    # -- tokens -----------------------------------------------------------------------
    def _token_info(self, row: Mapping[str, Any], now: datetime) -> TokenInfo:
        expires, revoked = self._dec_time(row["expires"]), self._dec_time(row["revoked"])
        if revoked is not None:
            status = TokenStatus.REVOKED
        elif expires is not None and expires <= now:
            status = TokenStatus.EXPIRED
        else:
            status = TokenStatus.LIVE
        return TokenInfo(
            id=row["id"],
            user=row["user_name"],
            created=self._dec_time(row["created"]),
            expires=expires,
            last_used=self._dec_time(row["last_used"]),
            revoked=revoked,
            status=status,
        )

    def create_token(self, user: str, expires_in_s: float | None = None) -> str:
        _check_text("user", user)
        if expires_in_s is not None:
            expires_in_s = float(expires_in_s)
            if not (math.isfinite(expires_in_s) and expires_in_s > 0):
                raise ValueError(f"expires_in_s must be a positive number, got {expires_in_s!r}")
        token = _TOKEN_PREFIX + secrets.token_urlsafe(32)
        with self._tx(write=True) as tx:
            now = self._now(tx)
            expires = None if expires_in_s is None else now + timedelta(seconds=expires_in_s)
            tx.run(
                "INSERT INTO tokens (hash, id, user_name, created, expires) VALUES (?, ?, ?, ?, ?)",
                (
                    _token_hash(token),
                    self.token_id(token),
                    user,
                    self._enc_time(now),
                    self._enc_time(expires),
                ),
            )
        return token

    def token_id(self, token: str) -> str:
        return _token_hash(token)[:_TOKEN_ID_DIGITS]

    def user_for_token(self, token: str) -> str | None:
        if not isinstance(token, str) or not token:
            return None
        with self._tx(write=False) as tx:
            row = tx.one("SELECT * FROM tokens WHERE hash = ?", (_token_hash(token),))
            now = self._now(tx)
        if row is None or self._token_info(row, now).status is not TokenStatus.LIVE:
            return None
        return str(row["user_name"])

    def authenticate(self, token: str, touch_every_s: float = 60.0) -> TokenInfo | None:
        if not isinstance(token, str) or not token:
            return None
        digest = _token_hash(token)  # an indexed lookup by hash: no comparison of secrets
        with self._tx(write=False) as tx:
            row = tx.one("SELECT * FROM tokens WHERE hash = ?", (digest,))
            now = self._now(tx)
        if row is None:
            return None
        info = self._token_info(row, now)
        every = timedelta(seconds=max(0.0, float(touch_every_s)))
        if info.status is not TokenStatus.LIVE or (
            info.last_used is not None and now - info.last_used < every
        ):
            return info
        try:
            with self._tx(write=True) as tx:
                now = self._now(tx)
                tx.run(
                    "UPDATE tokens SET last_used = ? WHERE hash = ?"
                    " AND (last_used IS NULL OR last_used <= ?)",
                    (self._enc_time(now), digest, self._enc_time(now - every)),
                )
        except StoreUnavailable:  # recording the use is best effort; the token is valid
            return info
        return self._token_info({**row, "last_used": self._enc_time(now)}, now)

    def list_tokens(self, user: str | None = None) -> list[TokenInfo]:
        where, params = ("", []) if user is None else (" WHERE user_name = ?", [user])
        with self._tx(write=False) as tx:
            rows = tx.rows(f"SELECT * FROM tokens{where} ORDER BY created, id", params)
            now = self._now(tx)
        return [self._token_info(r, now) for r in rows]

    def revoke_token(self, token_id: str) -> TokenInfo:
        _check_text("token_id", token_id)
        with self._tx(write=True) as tx:
            row = tx.one(f"SELECT * FROM tokens WHERE id = ?{self._for_update}", (token_id,))
            if row is None:
                raise NotFound(f"there is no token {token_id!r}; 'icgd token list' shows the ids")
            now = self._now(tx)
            if row["revoked"] is None:
                tx.run(
                    "UPDATE tokens SET revoked = ? WHERE id = ?", (self._enc_time(now), token_id)
                )
                row = {**row, "revoked": self._enc_time(now)}
        return self._token_info(row, now)

    def count_tokens(self) -> int:
        """Every token ever created counts, revoked and expired ones too (see the contract)."""
        with self._tx(write=False) as tx:
            row = tx.one("SELECT COUNT(*) AS n FROM tokens")
        return int(row["n"]) if row else 0
