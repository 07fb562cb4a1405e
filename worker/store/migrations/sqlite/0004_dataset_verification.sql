-- Version 4: a dataset may be `verifying` (a worker scans its values) and holds that
-- worker's claim: verifier_id, the claim's lease and the number of claims so far.
-- SQLite cannot change a CHECK constraint: the table is rebuilt. `uploads` refers to it
-- (ON DELETE CASCADE, which dropping the old table would fire), so its rows are set aside
-- and the table is made again as version 1 made it, with its indexes.
CREATE TABLE uploads_v4_keep AS SELECT * FROM uploads;
DROP TABLE uploads;
CREATE TABLE datasets_v4 (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    owner TEXT NOT NULL,
    name TEXT NOT NULL,
    files TEXT NOT NULL,
    metadata TEXT NOT NULL,
    status TEXT NOT NULL
        CHECK (status IN ('uploading', 'probing', 'verifying', 'ready', 'invalid')),
    info TEXT,
    reason TEXT,
    created INTEGER NOT NULL,
    updated INTEGER NOT NULL,
    verifier_id TEXT,
    verify_lease_expires INTEGER,
    verify_attempt INTEGER NOT NULL DEFAULT 0 CHECK (verify_attempt >= 0)
);
INSERT INTO datasets_v4 (seq, id, owner, name, files, metadata, status, info, reason, created,
    updated)
    SELECT seq, id, owner, name, files, metadata, status, info, reason, created, updated
    FROM datasets;
DROP TABLE datasets;
ALTER TABLE datasets_v4 RENAME TO datasets;
CREATE INDEX datasets_owner_seq ON datasets (owner, seq);
CREATE INDEX datasets_status_seq ON datasets (status, seq);
CREATE TABLE uploads (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    dataset_id TEXT NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    file_name TEXT NOT NULL,
    length INTEGER NOT NULL CHECK (length >= 0),
    sha256 TEXT,
    path TEXT NOT NULL,
    upload_offset INTEGER NOT NULL DEFAULT 0
        CHECK (upload_offset >= 0 AND upload_offset <= length),
    expires INTEGER,
    created INTEGER NOT NULL,
    updated INTEGER NOT NULL,
    completed INTEGER
);
INSERT INTO uploads SELECT * FROM uploads_v4_keep;
DROP TABLE uploads_v4_keep;
CREATE INDEX uploads_dataset ON uploads (dataset_id);
CREATE INDEX uploads_open_expires ON uploads (expires) WHERE completed IS NULL;
