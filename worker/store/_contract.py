"""The job-store contract: records, errors and the abstract `JobStore`.

Everything the service and the worker exchange through the store is defined here, so that
both backends (SQLite, PostgreSQL) implement one contract and one test suite checks it.
Times are timezone-aware UTC `datetime`s; JSON columns are plain dicts / lists.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from .progress_record import ProgressRecord

__all__ = [
    "Dataset",
    "DatasetStatus",
    "ErrorKind",
    "Heartbeat",
    "IllegalTransition",
    "Job",
    "JobError",
    "JobStatus",
    "JobStore",
    "NotFound",
    "StoreError",
    "StoreUnavailable",
    "TokenInfo",
    "TokenStatus",
    "Upload",
]


class StoreError(Exception):
    """Base class of every error the job store raises on purpose."""


class StoreUnavailable(StoreError):
    """The database cannot be opened or reached (bad URL, server down, schema too new)."""


class NotFound(StoreError, LookupError):
    """The job, dataset or upload does not exist (or belongs to another owner)."""


class IllegalTransition(StoreError):
    """The requested state change is not allowed from the record's current state."""


class JobStatus(enum.StrEnum):
    """Life cycle of a job: queued → running → succeeded | failed | cancelled."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def terminal(self) -> bool:
        """True for the states a job never leaves."""
        return self in (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED)


class ErrorKind(enum.StrEnum):
    """Why a job failed: the user's input, the system, or a worker that vanished."""

    USER_ERROR = "user_error"
    SYSTEM_ERROR = "system_error"
    WORKER_LOST = "worker_lost"


class DatasetStatus(enum.StrEnum):
    """Life cycle of a dataset: uploading → probing → verifying → ready | invalid.

    `probing`: the service checks the sha256 and the format (no value is read); `verifying`:
    a worker scans every value (`JobStore.claim_verification`); jobs may be created on a
    verifying dataset but start only once it is ready, and fail when it turns invalid.
    """

    UPLOADING = "uploading"
    PROBING = "probing"
    VERIFYING = "verifying"
    READY = "ready"
    INVALID = "invalid"


@dataclass(frozen=True)
class JobError:
    """The recorded cause of a failed job."""

    kind: ErrorKind
    detail: str


@dataclass(frozen=True)
class Job:
    """One reconstruction job as stored.

    `attempt` counts the claims of this job (0 while never started); a lease that expires, or
    a `requeue` after its process died, hands the job to the next claimer with `attempt + 1`,
    up to `max_attempts` (`release` gives the attempt back instead).
    `progress` is the JSON of the worker's last `ProgressRecord` (`progress_record` reads
    it).  `worker_id` is the current holder, or the last one once the job is finished.
    """

    id: str
    owner: str
    dataset_id: str
    status: JobStatus
    config: dict[str, Any]
    labels: dict[str, Any]
    progress: dict[str, Any]
    attempt: int
    max_attempts: int
    worker_id: str | None
    lease_expires: datetime | None
    cancel_requested: bool
    error: JobError | None
    result_path: str | None
    created: datetime
    started: datetime | None
    updated: datetime
    finished: datetime | None

    @property
    def progress_record(self) -> ProgressRecord:
        """The stored progress, as its record."""
        return ProgressRecord.from_json(self.progress)


@dataclass(frozen=True)
class Heartbeat:
    """Answer to a heartbeat.

    `lease_held` is False when the caller no longer holds the job (it was reclaimed,
    finished or taken by another worker): the caller must stop and write nothing.
    """

    lease_held: bool
    cancel_requested: bool


@dataclass(frozen=True)
class Dataset:
    """An uploaded (or server-side) dataset; `files` are `{name, size, sha256}` dicts.

    While `verifying`, `verifier_id` is the worker scanning its values (None: nobody yet),
    `verify_lease_expires` when that claim lapses, and `verify_attempt` counts the claims.
    """

    id: str
    owner: str
    name: str
    files: list[dict[str, Any]]
    metadata: dict[str, Any]
    status: DatasetStatus
    info: dict[str, Any] | None
    reason: str | None
    created: datetime
    updated: datetime
    verifier_id: str | None = None
    verify_lease_expires: datetime | None = None
    verify_attempt: int = 0


@dataclass(frozen=True)
class Upload:
    """A resumable upload of one dataset file; `offset` bytes are durably received."""

    id: str
    dataset_id: str
    file_name: str
    length: int
    sha256: str | None
    path: str
    offset: int
    expires: datetime | None
    created: datetime
    updated: datetime
    completed: datetime | None


class TokenStatus(enum.StrEnum):
    """Whether an API token authenticates: live, or refused since revoked or expired."""

    LIVE = "live"
    REVOKED = "revoked"
    EXPIRED = "expired"


@dataclass(frozen=True)
class TokenInfo:
    """An API token as stored: never the token nor its hash, only what identifies it.

    `id` is the first 12 hex digits of the token's sha256 (`JobStore.token_id`); `status` is
    computed from `revoked` and `expires` by the database's clock when the record is read.
    """

    id: str
    user: str
    created: datetime
    expires: datetime | None
    last_used: datetime | None
    revoked: datetime | None
    status: TokenStatus


class JobStore(ABC):
    """The job table (the truth), datasets, uploads and API tokens of one deployment.

    A job's status changes only as `worker.store.JOB_TRANSITIONS` allows, for the actor
    asking (submitter, worker, supervisor); any other change raises `ForbiddenTransition`
    (an `IllegalTransition`) and leaves the job as it was.
    """

    # -- jobs -------------------------------------------------------------------------
    @abstractmethod
    def create_job(
        self,
        owner: str,
        dataset_id: str,
        config: dict[str, Any],
        labels: dict[str, Any] | None = None,
        max_attempts: int = 3,
    ) -> Job:
        """Queue a job on `owner`'s dataset; raises NotFound for an unknown dataset and
        IllegalTransition for an `invalid` one (a `verifying` one is fine: see `claim`)."""

    @abstractmethod
    def get_job(self, job_id: str, owner: str | None = None) -> Job | None:
        """The job, or None; with `owner`, other owners' jobs are None too."""

    @abstractmethod
    def list_jobs(
        self,
        owner: str | None = None,
        status: JobStatus | str | None = None,
        limit: int = 50,
        offset: int = 0,
    ) -> list[Job]:
        """Jobs newest first, optionally of one owner and/or one status."""

    @abstractmethod
    def count_jobs(self, owner: str | None = None, status: JobStatus | str | None = None) -> int:
        """Number of jobs `list_jobs` would page through."""

    @abstractmethod
    def claim(self, worker_id: str, lease_s: float) -> Job | None:
        """Atomically take the oldest queued (or lease-expired) job, or None; a job whose
        dataset is still `verifying` waits (it is not taken until the dataset is ready)."""

    @abstractmethod
    def heartbeat(
        self,
        job_id: str,
        worker_id: str,
        lease_s: float,
        progress: ProgressRecord | Mapping[str, Any] | None = None,
    ) -> Heartbeat:
        """Renew the lease and store `progress` (a record, or its JSON, which is checked:
        ValueError when it is not one); tells whether a cancel was requested."""

    @abstractmethod
    def finish(self, job_id: str, worker_id: str, result_path: str) -> Job:
        """running → succeeded, by the lease holder."""

    @abstractmethod
    def fail(self, job_id: str, worker_id: str, kind: ErrorKind | str, detail: str) -> Job:
        """running → failed with an error kind and a human-readable detail."""

    @abstractmethod
    def mark_cancelled(self, job_id: str, worker_id: str, result_path: str | None = None) -> Job:
        """running (cancel requested) → cancelled, with the partial results if any."""

    @abstractmethod
    def release(self, job_id: str, worker_id: str) -> Job:
        """running → queued (worker shutting down); the attempt is not counted."""

    @abstractmethod
    def requeue(self, job_id: str, worker_id: str, reason: str) -> Job:
        """The holder's process died without recording an outcome: retry or give up.

        running → queued keeping the attempt (the next claim counts attempt + 1) while
        `attempt < max_attempts`, with `reason` in the progress message; on the last attempt
        running → failed (`worker_lost`, detail = `reason` and the attempt count); with a
        cancel requested, running → cancelled.  Returns the job in its new state.
        """

    @abstractmethod
    def request_cancel(self, job_id: str) -> Job:
        """queued → cancelled at once; running → cancel requested (seen in heartbeats)."""

    @abstractmethod
    def reclaim_expired(self) -> list[str]:
        """Requeue, fail (`worker_lost`) or cancel jobs whose lease expired; their ids."""

    @abstractmethod
    def delete_job(self, job_id: str) -> Job:
        """Delete a job that is not running; returns the deleted record."""

    # -- datasets ---------------------------------------------------------------------
    @abstractmethod
    def create_dataset(
        self,
        owner: str,
        name: str,
        files: list[dict[str, Any]],
        metadata: dict[str, Any] | None = None,
    ) -> Dataset:
        """Record a new dataset in status `uploading`."""

    @abstractmethod
    def get_dataset(self, dataset_id: str, owner: str | None = None) -> Dataset | None:
        """The dataset, or None; with `owner`, other owners' datasets are None too."""

    @abstractmethod
    def list_datasets(
        self,
        owner: str | None = None,
        status: DatasetStatus | str | None = None,
        limit: int = 50,
        offset: int = 0,
    ) -> list[Dataset]:
        """Datasets newest first."""

    @abstractmethod
    def update_dataset(
        self,
        dataset_id: str,
        status: DatasetStatus | str,
        info: dict[str, Any] | None = None,
        reason: str | None = None,
    ) -> Dataset:
        """Set the status (and the probe `info` or the `reason` it is invalid); any
        verifier's claim is dropped. Made `invalid`, its queued jobs fail with `reason`."""

    @abstractmethod
    def delete_dataset(self, dataset_id: str) -> Dataset:
        """Delete a dataset and its uploads; refused while a queued/running job uses it."""

    # -- dataset verification (the worker's value scan) -------------------------------
    @abstractmethod
    def claim_verification(
        self, verifier_id: str, lease_s: float, max_attempts: int = 3
    ) -> Dataset | None:
        """Atomically take the oldest `verifying` dataset nobody holds (or whose verifier's
        lease expired) for `verifier_id`, with `verify_attempt + 1`; None when there is none.

        A dataset whose `max_attempts`-th claim lapsed is made `invalid` instead (its
        verifier keeps dying), with its queued jobs."""

    @abstractmethod
    def renew_verification(self, dataset_id: str, verifier_id: str, lease_s: float) -> bool:
        """Extend the holder's lease; False when `verifier_id` no longer holds the dataset
        (it must stop and record nothing)."""

    @abstractmethod
    def finish_verification(
        self,
        dataset_id: str,
        verifier_id: str,
        info: dict[str, Any] | None = None,
        reason: str | None = None,
    ) -> Dataset:
        """The holder's outcome: `ready` with `info` merged into the dataset's info, or
        (with `reason`) `invalid`, failing its queued jobs with that reason. Exactly one of
        `info` and `reason`; IllegalTransition unless `verifier_id` holds the dataset."""

    @abstractmethod
    def release_verification(self, dataset_id: str, verifier_id: str) -> Dataset:
        """The holder gives the dataset back unverified (it is stopping): the attempt is
        not counted; IllegalTransition unless `verifier_id` holds it."""

    # -- uploads ----------------------------------------------------------------------
    @abstractmethod
    def create_upload(
        self,
        dataset_id: str,
        file_name: str,
        length: int,
        sha256: str | None,
        path: str,
        expires: datetime | None,
    ) -> Upload:
        """Record a resumable upload of `length` bytes into `path`, at offset 0."""

    @abstractmethod
    def get_upload(self, upload_id: str) -> Upload | None:
        """The upload, or None."""

    @abstractmethod
    def list_uploads(self, dataset_id: str) -> list[Upload]:
        """The uploads of one dataset, oldest first."""

    @abstractmethod
    def advance_upload(self, upload_id: str, expected_offset: int, new_offset: int) -> bool:
        """Compare-and-set the offset; False when it was not `expected_offset`."""

    @abstractmethod
    def complete_upload(self, upload_id: str) -> Upload:
        """Mark an upload whose offset reached its length as complete."""

    @abstractmethod
    def delete_upload(self, upload_id: str) -> None:
        """Forget an upload (the caller removes the file)."""

    @abstractmethod
    def expired_uploads(self, now: datetime) -> list[Upload]:
        """Incomplete uploads whose expiry is before `now`."""

    # -- tokens -----------------------------------------------------------------------
    @abstractmethod
    def create_token(self, user: str, expires_in_s: float | None = None) -> str:
        """A new random API token for `user` (expiring after `expires_in_s` seconds, or
        never); only its sha256 is stored, so the caller shows it once."""

    @abstractmethod
    def token_id(self, token: str) -> str:
        """The id `list_tokens` shows for `token` (no database access)."""

    @abstractmethod
    def user_for_token(self, token: str) -> str | None:
        """The user of a live token; None when unknown, revoked or expired."""

    @abstractmethod
    def authenticate(self, token: str, touch_every_s: float = 60.0) -> TokenInfo | None:
        """The record of `token` (revoked or expired too, so the caller can say why it is
        refused), or None when unknown. A live token's `last_used` is written only when older
        than `touch_every_s`, so a busy client is not one write per request."""

    @abstractmethod
    def list_tokens(self, user: str | None = None) -> list[TokenInfo]:
        """Every token (of `user`), oldest first, revoked and expired ones included."""

    @abstractmethod
    def revoke_token(self, token_id: str) -> TokenInfo:
        """Revoke a token at once (NotFound if no such id); revoking again changes nothing."""

    @abstractmethod
    def count_tokens(self) -> int:
        """Number of tokens ever created, revoked and expired ones included.

        Zero means the service may run open on loopback. Revoked tokens still count (and
        none is ever deleted), so a server that had tokens never falls back to open mode.
        """

    # -- housekeeping -----------------------------------------------------------------
    @abstractmethod
    def schema_version(self) -> int:
        """The schema version of the open database."""

    @abstractmethod
    def ping(self) -> None:
        """Raise StoreUnavailable unless the database answers."""

    @abstractmethod
    def close(self) -> None:
        """Close every pooled connection."""

    def __enter__(self) -> JobStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
