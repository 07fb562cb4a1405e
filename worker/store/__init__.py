"""The job store: jobs, datasets, uploads and API tokens in SQLite or PostgreSQL.

Imports only the standard library (and, for PostgreSQL, the psycopg driver, lazily).
The service enqueues through this package and never imports the rest of `worker`.
A job's status changes only as `JOB_TRANSITIONS` allows (else `ForbiddenTransition`), and
its progress is a `ProgressRecord`, the one shape the worker writes and everyone reads.
"""

from __future__ import annotations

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
from ._transitions import JOB_TRANSITIONS, Actor, ForbiddenTransition
from .progress_record import ProgressRecord, StageMetrics, StageProgress, StageStatus

__all__ = [
    "JOB_TRANSITIONS",
    "Actor",
    "Dataset",
    "DatasetStatus",
    "ErrorKind",
    "ForbiddenTransition",
    "Heartbeat",
    "IllegalTransition",
    "Job",
    "JobError",
    "JobStatus",
    "JobStore",
    "NotFound",
    "ProgressRecord",
    "StageMetrics",
    "StageProgress",
    "StageStatus",
    "StoreError",
    "StoreUnavailable",
    "TokenInfo",
    "TokenStatus",
    "Upload",
    "open_store",
]


def open_store(url: str) -> JobStore:
    """Open (creating and migrating as needed) the store at `url`.

    `sqlite:///abs/path.db` (an absolute path) or `postgresql://user@host/db`.
    """
    if not isinstance(url, str):
        raise TypeError(f"the store URL must be a string, got {type(url).__name__}")
    if url.startswith("sqlite://"):
        from .sqlite import SQLiteJobStore

        path = url[len("sqlite://") :]
        if not path.startswith("/") or path in ("/", "/:memory:"):
            raise StoreUnavailable(
                f"bad SQLite URL {url!r}: use sqlite:///absolute/path/to/jobs.db"
            )
        return SQLiteJobStore("/" + path.lstrip("/"))
    if url.startswith(("postgresql://", "postgres://")):
        from .postgres import PostgresJobStore

        return PostgresJobStore(url)
    raise StoreUnavailable(
        f"unsupported job store URL {url.split(':', 1)[0]!r}://...: use"
        " sqlite:///absolute/path.db or postgresql://user@host/dbname"
    )
