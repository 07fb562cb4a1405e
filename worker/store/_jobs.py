"""Job records of the SQL store: the queue, leases, and every status change of a job.

Each status change goes through `_move`, which checks the life-cycle table
(`_transitions.JOB_TRANSITIONS`) for the actor asking, inside the transaction that locked the
row.  What becomes of a job whose holder is gone (cancelled, failed `worker_lost`, or queued
again) is decided once, in `_lost_lease`, for the reclaim sweep and `requeue` alike.  The
claim locks the oldest queued row whose dataset is not `verifying` (`FOR UPDATE SKIP LOCKED`
on PostgreSQL; SQLite's writer lock) and moves it in the same transaction.
"""

from __future__ import annotations

import uuid
from collections.abc import Mapping
from datetime import datetime, timedelta
from typing import Any

from ._contract import (
    DatasetStatus,
    ErrorKind,
    Heartbeat,
    IllegalTransition,
    Job,
    JobError,
    JobStatus,
    NotFound,
)
from ._sqlbase import SqlBase, _check_lease, _check_page, _check_text, _choice, _Tx
from ._transitions import Actor, check_transition
from .progress_record import ProgressRecord

__all__ = ["JobRecords"]

_WORKER_LOST_DETAIL = (
    "the worker running this job stopped renewing its lease on its last allowed attempt "
    "({attempt} of {max_attempts}); it was probably killed or ran out of memory. "
    "Submit the job again, with a smaller dataset or a larger worker if it keeps happening."
)
_LAST_ATTEMPT_DETAIL = "{reason}; this was the last allowed attempt ({attempt} of {max_attempts})"
_DATASET_INVALID_DETAIL = (
    "the dataset {dataset_id} this job waited for turned out invalid: {reason}"
)
_REQUEUED_MESSAGE = "attempt {attempt} of {max_attempts} was lost ({reason}); queued to run again"


def _initial_progress() -> dict[str, Any]:
    """The progress record of a job nobody has run yet, as stored."""
    return ProgressRecord().to_json()


def _progress_record(progress: ProgressRecord | Mapping[str, Any]) -> ProgressRecord:
    """`progress` as a record: a mapping is read (and checked) as the record's JSON."""
    if isinstance(progress, ProgressRecord):
        return progress
    if not isinstance(progress, Mapping):
        raise ValueError(f"progress must be a ProgressRecord, got {type(progress).__name__}")
    return ProgressRecord.from_json(progress)


class JobRecords(SqlBase):
    """The `jobs` table and its life cycle."""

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
            created=self._need_time(row["created"]),
            started=self._dec_time(row["started"]),
            updated=self._need_time(row["updated"]),
            finished=self._dec_time(row["finished"]),
        )

    # -- the one way a status changes -------------------------------------------------
    def _move(
        self,
        tx: _Tx,
        row: Mapping[str, Any],
        target: JobStatus,
        actor: Actor,
        action: str,
        changes: Mapping[str, Any],
        *,
        now: datetime | None = None,
    ) -> Mapping[str, Any]:
        """Move the locked job `row` to `target` for `actor` (refused unless the life-cycle
        table allows it), writing the columns `changes`; the updated row.

        Every change stamps `updated` (at `now`, default the database's now); a finished job
        also gets `finished` and loses its lease."""
        current = JobStatus(row["status"])
        check_transition(row["id"], current, target, actor, action)
        t = self._enc_time(self._now(tx) if now is None else now)
        fields: dict[str, Any] = {"status": target.value, **changes, "updated": t}
        if target.terminal:
            fields |= {"lease_expires": None, "finished": t}
        sets = ", ".join(f"{name} = ?" for name in fields)
        out = tx.one(
            f"UPDATE jobs SET {sets} WHERE id = ? AND status = ? RETURNING *",
            [*fields.values(), row["id"], current.value],
        )
        if out is None:  # the row is locked: only a broken lock gets here
            raise IllegalTransition(f"job {row['id']} changed while it was locked")
        return out

    def _lost_lease(
        self, row: Mapping[str, Any], reason: str | None
    ) -> tuple[JobStatus, dict[str, Any]]:
        """What becomes of the running job `row` whose holder is gone, and the columns to
        write: cancelled when a cancel was asked, failed `worker_lost` on its last allowed
        attempt, else queued for the next claim (which counts attempt + 1).

        `reason` says how the holder was lost (its process died, ...); None: the lease
        expired unrenewed."""
        attempt, most = int(row["attempt"]), int(row["max_attempts"])
        if row["cancel_requested"]:
            return JobStatus.CANCELLED, {}
        if attempt >= most:
            detail = (
                _WORKER_LOST_DETAIL.format(attempt=attempt, max_attempts=most)
                if reason is None
                else _LAST_ATTEMPT_DETAIL.format(reason=reason, attempt=attempt, max_attempts=most)
            )
            return JobStatus.FAILED, {
                "error_kind": ErrorKind.WORKER_LOST.value,
                "error_detail": detail,
            }
        changes: dict[str, Any] = {"worker_id": None, "lease_expires": None}
        if reason is not None:
            message = _REQUEUED_MESSAGE.format(reason=reason, attempt=attempt, max_attempts=most)
            record = ProgressRecord.from_json(self._dec_json(row["progress"]))
            changes["progress"] = self._enc_json("progress", record.with_message(message).to_json())
        return JobStatus.QUEUED, changes

    def _locked_job(self, tx: _Tx, job_id: str) -> Mapping[str, Any]:
        row = tx.one("SELECT * FROM jobs WHERE id = ?" + self._for_update, (job_id,))
        if row is None:
            raise NotFound(f"job {job_id!r} does not exist")
        return row

    @staticmethod
    def _require_holder(row: Mapping[str, Any], worker_id: str, action: str) -> None:
        if row["worker_id"] != worker_id:
            raise IllegalTransition(
                f"cannot {action} job {row['id']}: it is held by worker {row['worker_id']!r},"
                f" not {worker_id!r} (the lease was lost)"
            )

    def _by_holder(
        self,
        job_id: str,
        worker_id: str,
        action: str,
        target: JobStatus,
        changes: Mapping[str, Any],
        require_cancel: bool = False,
    ) -> Job:
        """The lease holder's move of a running job to `target` (finish, fail, cancelled)."""
        with self._tx(write=True) as tx:
            row = self._locked_job(tx, job_id)
            check_transition(job_id, JobStatus(row["status"]), target, Actor.WORKER, action)
            self._require_holder(row, worker_id, action)
            if require_cancel and not row["cancel_requested"]:
                raise IllegalTransition(
                    f"cannot {action} job {job_id}: no cancellation was requested"
                )
            out = self._move(tx, row, target, Actor.WORKER, action, changes)
        return self._job(out)

    # -- submit and read --------------------------------------------------------------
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
            # Locked, so that it cannot turn invalid (failing its queued jobs) meanwhile.
            dataset = tx.one(
                "SELECT status, reason FROM datasets WHERE id = ? AND owner = ?" + self._for_update,
                (dataset_id, owner),
            )
            if dataset is None:
                raise NotFound(f"dataset {dataset_id!r} does not exist (for owner {owner!r})")
            if dataset["status"] == DatasetStatus.INVALID:
                raise IllegalTransition(
                    f"dataset {dataset_id} is invalid ({dataset['reason']}); jobs need a ready"
                    " dataset"
                )
            now = self._enc_time(self._now(tx))
            row = tx.one(
                "INSERT INTO jobs (id, owner, dataset_id, status, config, labels, progress,"
                " attempt, max_attempts, cancel_requested, created, updated)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, 0, ?, ?, ?, ?) RETURNING *",
                (
                    str(uuid.uuid4()),
                    owner,
                    dataset_id,
                    JobStatus.QUEUED.value,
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

    # -- the queue and its leases -----------------------------------------------------
    def _reclaim(self, tx: _Tx, now: datetime) -> list[str]:
        """Settle every running job whose lease expired before `now`.

        Rows another transaction holds are skipped (PostgreSQL), so concurrent sweeps never
        wait on each other; the next sweep takes what this one skipped.
        """
        expired = tx.rows(
            "SELECT * FROM jobs WHERE status = ? AND lease_expires < ?"
            f" ORDER BY seq{self._skip_locked}",
            (JobStatus.RUNNING.value, self._enc_time(now)),
        )
        for row in expired:
            target, changes = self._lost_lease(row, reason=None)
            self._move(tx, row, target, Actor.SUPERVISOR, "reclaim", changes, now=now)
        return [str(row["id"]) for row in expired]

    def reclaim_expired(self) -> list[str]:
        with self._tx(write=True) as tx:
            return self._reclaim(tx, self._now(tx))

    def claim(self, worker_id: str, lease_s: float) -> Job | None:
        _check_text("worker_id", worker_id)
        lease = _check_lease(lease_s)
        with self._tx(write=True) as tx:
            now = self._now(tx)
            self._reclaim(tx, now)
            row = tx.one(  # a job waits while the worker's value scan of its dataset runs
                "SELECT * FROM jobs WHERE status = ? AND NOT EXISTS (SELECT 1 FROM datasets"
                " WHERE datasets.id = jobs.dataset_id AND datasets.status = ?)"
                f" ORDER BY seq LIMIT 1{self._skip_locked}",
                (JobStatus.QUEUED.value, DatasetStatus.VERIFYING.value),
            )
            if row is None:
                return None
            changes = {
                "worker_id": worker_id,
                "lease_expires": self._enc_time(now + timedelta(seconds=lease)),
                "attempt": int(row["attempt"]) + 1,
                "started": self._enc_time(self._dec_time(row["started"]) or now),
            }
            out = self._move(tx, row, JobStatus.RUNNING, Actor.WORKER, "claim", changes, now=now)
        return self._job(out)

    def heartbeat(
        self,
        job_id: str,
        worker_id: str,
        lease_s: float,
        progress: ProgressRecord | Mapping[str, Any] | None = None,
    ) -> Heartbeat:
        lease = _check_lease(lease_s)
        encoded = (
            None
            if progress is None
            else self._enc_json("progress", _progress_record(progress).to_json())
        )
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

    # -- the holder's outcomes --------------------------------------------------------
    def finish(self, job_id: str, worker_id: str, result_path: str) -> Job:
        _check_text("result_path", result_path)
        return self._by_holder(
            job_id, worker_id, "finish", JobStatus.SUCCEEDED, {"result_path": result_path}
        )

    def fail(self, job_id: str, worker_id: str, kind: ErrorKind | str, detail: str) -> Job:
        error_kind = ErrorKind(_choice("kind", kind, ErrorKind))
        return self._by_holder(
            job_id,
            worker_id,
            "fail",
            JobStatus.FAILED,
            {"error_kind": error_kind.value, "error_detail": str(detail)},
        )

    def mark_cancelled(self, job_id: str, worker_id: str, result_path: str | None = None) -> Job:
        return self._by_holder(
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
            if row["cancel_requested"]:
                target, changes = JobStatus.CANCELLED, {}
            else:  # the attempt is given back: the next claim counts it again
                target = JobStatus.QUEUED
                changes = {
                    "worker_id": None,
                    "lease_expires": None,
                    "attempt": int(row["attempt"]) - 1,
                }
            check_transition(job_id, JobStatus(row["status"]), target, Actor.WORKER, "release")
            self._require_holder(row, worker_id, "release")
            out = self._move(tx, row, target, Actor.WORKER, "release", changes)
        return self._job(out)

    def requeue(self, job_id: str, worker_id: str, reason: str) -> Job:
        reason = _check_text("reason", reason)
        with self._tx(write=True) as tx:
            row = self._locked_job(tx, job_id)
            target, changes = self._lost_lease(row, reason)
            check_transition(job_id, JobStatus(row["status"]), target, Actor.SUPERVISOR, "requeue")
            self._require_holder(row, worker_id, "requeue")
            out = self._move(tx, row, target, Actor.SUPERVISOR, "requeue", changes)
        return self._job(out)

    def _fail_waiting_jobs(self, tx: _Tx, dataset_id: str, reason: str) -> list[str]:
        """Fail (`user_error`, the dataset's `reason`) every queued job of a dataset that
        turned invalid in this transaction; their ids."""
        rows = tx.rows(
            "SELECT * FROM jobs WHERE dataset_id = ? AND status = ? ORDER BY seq"
            + self._for_update,
            (dataset_id, JobStatus.QUEUED.value),
        )
        changes = {
            "error_kind": ErrorKind.USER_ERROR.value,
            "error_detail": _DATASET_INVALID_DETAIL.format(dataset_id=dataset_id, reason=reason),
        }
        for row in rows:
            self._move(tx, row, JobStatus.FAILED, Actor.SUPERVISOR, "fail", changes)
        return [str(row["id"]) for row in rows]

    # -- the submitter's requests -----------------------------------------------------
    def request_cancel(self, job_id: str) -> Job:
        with self._tx(write=True) as tx:
            row = self._locked_job(tx, job_id)
            status = JobStatus(row["status"])
            if status is JobStatus.RUNNING:  # cooperative: the holder sees it in heartbeats
                if not row["cancel_requested"]:
                    t = self._enc_time(self._now(tx))
                    flagged = tx.one(
                        "UPDATE jobs SET cancel_requested = ?, updated = ? WHERE id = ?"
                        " RETURNING *",
                        (True, t, job_id),
                    )
                    assert flagged is not None  # the row is locked
                    row = flagged
            elif status is JobStatus.CANCELLED:  # asking again changes nothing
                pass
            elif status is JobStatus.QUEUED or status.terminal:  # the table refuses finished
                row = self._move(
                    tx,
                    row,
                    JobStatus.CANCELLED,
                    Actor.SUBMITTER,
                    "cancel",
                    {"cancel_requested": True},
                )
            else:
                raise AssertionError(f"unhandled job status {status!r}")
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
