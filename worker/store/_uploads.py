"""Upload records of the SQL store: resumable uploads with a compare-and-set offset."""

from __future__ import annotations

import secrets
from collections.abc import Mapping
from datetime import datetime
from typing import Any

from ._contract import IllegalTransition, NotFound, Upload
from ._sqlbase import SqlBase, _check_text

__all__ = ["UploadRecords"]


class UploadRecords(SqlBase):
    """The `uploads` table."""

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
            created=self._need_time(row["created"]),
            updated=self._need_time(row["updated"]),
            completed=self._dec_time(row["completed"]),
        )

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
