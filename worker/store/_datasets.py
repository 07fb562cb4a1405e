"""Dataset records of the SQL store: create, read, list, set the status, delete."""

from __future__ import annotations

import uuid
from collections.abc import Mapping
from typing import Any

from ._contract import Dataset, DatasetStatus, IllegalTransition, JobStatus, NotFound
from ._sqlbase import SqlBase, _check_page, _check_text, _choice

__all__ = ["DatasetRecords"]


class DatasetRecords(SqlBase):
    """The `datasets` table."""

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
