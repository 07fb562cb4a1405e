"""Dataset records of the SQL store: create, read, list, set the status, delete, and the
worker's claim on a `verifying` dataset (its value scan).

The verification claim works like a job's: the oldest `verifying` dataset nobody holds, or
whose holder's lease lapsed, is taken in one transaction (`FOR UPDATE SKIP LOCKED` on
PostgreSQL, SQLite's writer lock) with `verify_attempt + 1`; the holder renews the lease while
it scans and records the outcome. Whenever a dataset turns `invalid` its queued jobs fail in
the same transaction (`_fail_waiting_jobs`, with the job records), and `create_job` locks the
dataset row and refuses an invalid one, so no job waits for a dataset that will never be ready.
"""

from __future__ import annotations

import uuid
from abc import abstractmethod
from collections.abc import Mapping
from datetime import timedelta
from typing import Any

from ._contract import Dataset, DatasetStatus, IllegalTransition, JobStatus, NotFound
from ._sqlbase import SqlBase, _check_lease, _check_page, _check_text, _choice, _Tx

__all__ = ["DatasetRecords"]

_VERIFY_LOST_REASON = (
    "the value scan of this dataset was interrupted {attempts} times (the worker verifying it "
    "stopped each time: killed, or out of memory?); delete the dataset and upload it again, or "
    "tell the administrator"
)


class DatasetRecords(SqlBase):
    """The `datasets` table."""

    @abstractmethod
    def _fail_waiting_jobs(self, tx: _Tx, dataset_id: str, reason: str) -> list[str]:
        """Fail the queued jobs of the dataset that just turned invalid (the job records
        implement it); their ids."""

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
            created=self._need_time(row["created"]),
            updated=self._need_time(row["updated"]),
            verifier_id=row["verifier_id"],
            verify_lease_expires=self._dec_time(row["verify_lease_expires"]),
            verify_attempt=int(row["verify_attempt"]),
        )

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
        encoded = None if info is None else self._enc_json("info", info)
        with self._tx(write=True) as tx:
            t = self._enc_time(self._now(tx))
            # A new `verifying` starts counting the claims again; any claim is dropped.
            attempt = "0" if new is DatasetStatus.VERIFYING else "verify_attempt"
            row = tx.one(
                "UPDATE datasets SET status = ?, info = ?, reason = ?, updated = ?,"
                f" verifier_id = NULL, verify_lease_expires = NULL, verify_attempt = {attempt}"
                " WHERE id = ? RETURNING *",
                (new.value, encoded, reason, t, dataset_id),
            )
            if row is not None and new is DatasetStatus.INVALID:
                self._fail_waiting_jobs(tx, dataset_id, str(reason))
        if row is None:
            raise NotFound(f"dataset {dataset_id!r} does not exist")
        return self._dataset(row)

    # -- the worker's value scan ------------------------------------------------------
    def claim_verification(
        self, verifier_id: str, lease_s: float, max_attempts: int = 3
    ) -> Dataset | None:
        _check_text("verifier_id", verifier_id)
        lease = _check_lease(lease_s)
        if isinstance(max_attempts, bool) or not isinstance(max_attempts, int) or max_attempts < 1:
            raise ValueError(f"max_attempts must be an integer >= 1, got {max_attempts!r}")
        with self._tx(write=True) as tx:
            now = self._now(tx)
            t = self._enc_time(now)
            while True:
                row = tx.one(
                    "SELECT * FROM datasets WHERE status = ?"
                    " AND (verifier_id IS NULL OR verify_lease_expires < ?)"
                    f" ORDER BY seq LIMIT 1{self._skip_locked}",
                    (DatasetStatus.VERIFYING.value, t),
                )
                if row is None:
                    return None
                attempts = int(row["verify_attempt"])
                if row["verifier_id"] is not None and attempts >= max_attempts:
                    self._invalid(tx, row["id"], _VERIFY_LOST_REASON.format(attempts=attempts), t)
                    continue  # its verifiers keep dying: give up on it, look for the next
                out = tx.one(
                    "UPDATE datasets SET verifier_id = ?, verify_lease_expires = ?,"
                    " verify_attempt = ?, updated = ? WHERE id = ? RETURNING *",
                    (
                        verifier_id,
                        self._enc_time(now + timedelta(seconds=lease)),
                        attempts + 1,
                        t,
                        row["id"],
                    ),
                )
                assert out is not None  # the row is locked
                return self._dataset(out)

    def renew_verification(self, dataset_id: str, verifier_id: str, lease_s: float) -> bool:
        lease = _check_lease(lease_s)
        with self._tx(write=True) as tx:
            expires = self._enc_time(self._now(tx) + timedelta(seconds=lease))
            renewed = tx.run(
                "UPDATE datasets SET verify_lease_expires = ?"
                " WHERE id = ? AND status = ? AND verifier_id = ?",
                (expires, dataset_id, DatasetStatus.VERIFYING.value, verifier_id),
            )
        return renewed == 1

    def finish_verification(
        self,
        dataset_id: str,
        verifier_id: str,
        info: dict[str, Any] | None = None,
        reason: str | None = None,
    ) -> Dataset:
        if (info is None) == (not reason):
            raise ValueError("finish a verification with either the scan's info or a reason")
        with self._tx(write=True) as tx:
            row = self._held(tx, dataset_id, verifier_id, "finish the verification of")
            t = self._enc_time(self._now(tx))
            if reason:
                out = self._invalid(tx, dataset_id, reason, t)
            else:
                merged = {**(self._dec_json(row["info"]) if row["info"] is not None else {})}
                merged.update(info or {})
                out = tx.one(
                    "UPDATE datasets SET status = ?, info = ?, reason = NULL, updated = ?,"
                    " verifier_id = NULL, verify_lease_expires = NULL WHERE id = ? RETURNING *",
                    (DatasetStatus.READY.value, self._enc_json("info", merged), t, dataset_id),
                )
            assert out is not None  # the row is locked
        return self._dataset(out)

    def release_verification(self, dataset_id: str, verifier_id: str) -> Dataset:
        with self._tx(write=True) as tx:
            row = self._held(tx, dataset_id, verifier_id, "release")
            out = tx.one(
                "UPDATE datasets SET verifier_id = NULL, verify_lease_expires = NULL,"
                " verify_attempt = ?, updated = ? WHERE id = ? RETURNING *",
                (
                    max(0, int(row["verify_attempt"]) - 1),
                    self._enc_time(self._now(tx)),
                    dataset_id,
                ),
            )
            assert out is not None  # the row is locked
        return self._dataset(out)

    def _held(self, tx: _Tx, dataset_id: str, verifier_id: str, action: str) -> Mapping[str, Any]:
        """The locked row of a `verifying` dataset that `verifier_id` holds, else refused."""
        row = tx.one("SELECT * FROM datasets WHERE id = ?" + self._for_update, (dataset_id,))
        if row is None:
            raise NotFound(f"dataset {dataset_id!r} does not exist")
        if row["status"] != DatasetStatus.VERIFYING or row["verifier_id"] != verifier_id:
            raise IllegalTransition(
                f"cannot {action} dataset {dataset_id}: it is {row['status']}, held by"
                f" {row['verifier_id']!r}, not {verifier_id!r} (the claim was lost)"
            )
        return row

    def _invalid(self, tx: _Tx, dataset_id: str, reason: str, t: Any) -> Mapping[str, Any] | None:
        """Make the dataset `invalid` with `reason` (and no info, as `update_dataset` leaves
        it), dropping any claim, and fail its queued jobs; the updated row."""
        out = tx.one(
            "UPDATE datasets SET status = ?, reason = ?, info = NULL, updated = ?,"
            " verifier_id = NULL, verify_lease_expires = NULL WHERE id = ? RETURNING *",
            (DatasetStatus.INVALID.value, reason, t, dataset_id),
        )
        if out is not None:
            self._fail_waiting_jobs(tx, dataset_id, reason)
        return out

    def delete_dataset(self, dataset_id: str) -> Dataset:
        with self._tx(write=True) as tx:
            row = tx.one("SELECT * FROM datasets WHERE id = ?" + self._for_update, (dataset_id,))
            if row is None:
                raise NotFound(f"dataset {dataset_id!r} does not exist")
            busy = tx.one(
                "SELECT id FROM jobs WHERE dataset_id = ? AND status IN (?, ?) LIMIT 1",
                (dataset_id, JobStatus.QUEUED.value, JobStatus.RUNNING.value),
            )
            if busy is not None:
                raise IllegalTransition(
                    f"cannot delete dataset {dataset_id}: job {busy['id']} still uses it;"
                    " cancel the job first"
                )
            tx.run("DELETE FROM uploads WHERE dataset_id = ?", (dataset_id,))
            tx.run("DELETE FROM datasets WHERE id = ?", (dataset_id,))
        return self._dataset(row)
