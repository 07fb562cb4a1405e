-- Version 1: jobs, datasets, uploads and API tokens.
CREATE TABLE datasets (
    seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    owner TEXT NOT NULL,
    name TEXT NOT NULL,
    files JSONB NOT NULL,
    metadata JSONB NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('uploading', 'probing', 'ready', 'invalid')),
    info JSONB,
    reason TEXT,
    created TIMESTAMPTZ NOT NULL,
    updated TIMESTAMPTZ NOT NULL
);

CREATE TABLE jobs (
    seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    owner TEXT NOT NULL,
    dataset_id TEXT NOT NULL,
    status TEXT NOT NULL
        CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    config JSONB NOT NULL,
    labels JSONB NOT NULL,
    progress JSONB NOT NULL,
    attempt INTEGER NOT NULL DEFAULT 0 CHECK (attempt >= 0),
    max_attempts INTEGER NOT NULL CHECK (max_attempts >= 1),
    worker_id TEXT,
    lease_expires TIMESTAMPTZ,
    cancel_requested BOOLEAN NOT NULL DEFAULT FALSE,
    error_kind TEXT CHECK (error_kind IN ('user_error', 'system_error', 'worker_lost')),
    error_detail TEXT,
    result_path TEXT,
    created TIMESTAMPTZ NOT NULL,
    started TIMESTAMPTZ,
    updated TIMESTAMPTZ NOT NULL,
    finished TIMESTAMPTZ
);

CREATE TABLE uploads (
    seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    dataset_id TEXT NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    file_name TEXT NOT NULL,
    length BIGINT NOT NULL CHECK (length >= 0),
    sha256 TEXT,
    path TEXT NOT NULL,
    upload_offset BIGINT NOT NULL DEFAULT 0
        CHECK (upload_offset >= 0 AND upload_offset <= length),
    expires TIMESTAMPTZ,
    created TIMESTAMPTZ NOT NULL,
    updated TIMESTAMPTZ NOT NULL,
    completed TIMESTAMPTZ
);

CREATE TABLE tokens (
    hash TEXT PRIMARY KEY,
    user_name TEXT NOT NULL,
    created TIMESTAMPTZ NOT NULL
);
