-- Version 1: jobs, datasets, uploads and API tokens.
-- Times are integer microseconds since 1970-01-01 UTC; JSON columns are TEXT.
CREATE TABLE datasets (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    owner TEXT NOT NULL,
    name TEXT NOT NULL,
    files TEXT NOT NULL,
    metadata TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('uploading', 'probing', 'ready', 'invalid')),
    info TEXT,
    reason TEXT,
    created INTEGER NOT NULL,
    updated INTEGER NOT NULL
);

CREATE TABLE jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    owner TEXT NOT NULL,
    dataset_id TEXT NOT NULL,
    status TEXT NOT NULL
        CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    config TEXT NOT NULL,
    labels TEXT NOT NULL,
    progress TEXT NOT NULL,
    attempt INTEGER NOT NULL DEFAULT 0 CHECK (attempt >= 0),
    max_attempts INTEGER NOT NULL CHECK (max_attempts >= 1),
    worker_id TEXT,
    lease_expires INTEGER,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    error_kind TEXT CHECK (error_kind IN ('user_error', 'system_error', 'worker_lost')),
    error_detail TEXT,
    result_path TEXT,
    created INTEGER NOT NULL,
    started INTEGER,
    updated INTEGER NOT NULL,
    finished INTEGER
);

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

CREATE TABLE tokens (
    hash TEXT PRIMARY KEY,
    user_name TEXT NOT NULL,
    created INTEGER NOT NULL
);
