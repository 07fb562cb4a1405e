"""The schema is versioned: an older database is upgraded on open and keeps its rows."""

from __future__ import annotations

import hashlib
from importlib import resources

import pytest

from worker.store import JobStatus, StoreUnavailable, TokenStatus, open_store

LATEST = 4
VERSIONS = list(range(1, LATEST + 1))


def _dialect(url: str) -> str:
    return "sqlite" if url.startswith("sqlite") else "postgres"


def _migration_sql(url: str, name: str) -> str:
    folder = resources.files("worker.store") / "migrations" / _dialect(url)
    return (folder / name).read_text("utf-8")


def _v1_sql(url: str) -> str:
    return _migration_sql(url, "0001_initial.sql")


def _indexes(url: str, raw_sql) -> set[str]:
    if _dialect(url) == "sqlite":
        rows = raw_sql(
            url, "SELECT name FROM sqlite_master WHERE type = 'index' AND sql IS NOT NULL"
        )
    else:
        rows = raw_sql(
            url,
            "SELECT indexname FROM pg_indexes WHERE schemaname = 'public'"
            " AND indexname NOT LIKE '%_pkey' AND indexname NOT LIKE '%_key'",
        )
    return {r[0] for r in rows}


def _make_version_1(url: str, raw_sql, token: str) -> None:
    """A database exactly as version 1 of the software left it, with one row per table."""
    raw_sql(url, _v1_sql(url), script=True)
    raw_sql(url, "CREATE TABLE schema_version (version INTEGER NOT NULL)")
    raw_sql(url, "INSERT INTO schema_version (version) VALUES (1)")
    if _dialect(url) == "sqlite":
        t = "1700000000000000"  # µs since the epoch: 2023-11-14T22:13:20Z
        cfg, files = "'{\"seed\": 3}'", '\'[{"name": "a.npy", "size": 8}]\''
    else:
        t = "'2023-11-14T22:13:20Z'"
        cfg, files = "'{\"seed\": 3}'::jsonb", '\'[{"name": "a.npy", "size": 8}]\'::jsonb'
    empty = "'{}'" if _dialect(url) == "sqlite" else "'{}'::jsonb"
    raw_sql(
        url,
        "INSERT INTO datasets (id, owner, name, files, metadata, status, created,"
        f" updated) VALUES ('ds1', 'alice', 'scan', {files}, {empty}, 'ready', {t}, {t})",
    )
    raw_sql(
        url,
        "INSERT INTO jobs (id, owner, dataset_id, status, config, labels, progress,"
        " attempt, max_attempts, created, updated) VALUES ('job1', 'alice', 'ds1',"
        f" 'queued', {cfg}, {empty}, {empty}, 0, 3, {t}, {t})",
    )
    raw_sql(
        url,
        "INSERT INTO uploads (id, dataset_id, file_name, length, path, upload_offset,"
        f" created, updated) VALUES ('up1', 'ds1', 'a.npy', 8, '/u/a', 4, {t}, {t})",
    )
    digest = hashlib.sha256(token.encode()).hexdigest()
    raw_sql(url, f"INSERT INTO tokens (hash, user_name, created) VALUES ('{digest}', 'alice', {t})")


def test_version_1_database_is_upgraded_keeping_its_rows(store_url: str, raw_sql) -> None:
    token = "icgd_version-one-token"
    _make_version_1(store_url, raw_sql, token)
    assert _indexes(store_url, raw_sql) == set()
    with open_store(store_url) as store:
        assert store.schema_version() == LATEST
        job = store.get_job("job1")
        assert (job.owner, job.dataset_id, job.status, job.config) == (
            "alice",
            "ds1",
            "queued",
            {"seed": 3},
        )
        assert job.created.isoformat() == "2023-11-14T22:13:20+00:00"
        assert store.get_dataset("ds1").files == [{"name": "a.npy", "size": 8}]
        assert store.get_upload("up1").offset == 4
        assert store.user_for_token(token) == "alice"
        claimed = store.claim("w1", 30)  # the upgraded database works
        assert (claimed.id, claimed.status) == ("job1", JobStatus.RUNNING)
    versions = [r[0] for r in raw_sql(store_url, "SELECT version FROM schema_version")]
    assert sorted(versions) == VERSIONS
    assert "jobs_status_seq" in _indexes(store_url, raw_sql)


def _make_version_2(url: str, raw_sql, token: str) -> None:
    """A database as version 2 left it: tokens without id, expiry, last use or revocation."""
    _make_version_1(url, raw_sql, token)
    raw_sql(url, _migration_sql(url, "0002_indexes.sql"), script=True)
    raw_sql(url, "INSERT INTO schema_version (version) VALUES (2)")


def test_version_2_token_keeps_working_after_the_upgrade(store_url: str, raw_sql) -> None:
    token = "icgd_version-two-token"
    _make_version_2(store_url, raw_sql, token)
    with open_store(store_url) as store:
        assert store.schema_version() == LATEST
        assert store.user_for_token(token) == "alice"
        info = store.authenticate(token)
        assert info.id == hashlib.sha256(token.encode()).hexdigest()[:12] == store.token_id(token)
        assert (info.user, info.status, info.expires, info.revoked) == (
            "alice",
            TokenStatus.LIVE,
            None,
            None,
        )
        assert info.created.isoformat() == "2023-11-14T22:13:20+00:00"
        assert info.last_used is not None  # the upgraded table records use
        assert store.list_tokens() == [info]
        assert store.count_tokens() == 1
        fresh = store.create_token("bob", expires_in_s=3600)  # new tokens live beside it
        assert store.user_for_token(fresh) == "bob"
        assert store.revoke_token(info.id).status is TokenStatus.REVOKED
        assert store.user_for_token(token) is None
        assert store.count_tokens() == 2
    versions = sorted(r[0] for r in raw_sql(store_url, "SELECT version FROM schema_version"))
    assert versions == VERSIONS


def _pg_schema(url: str, raw_sql) -> list[tuple]:
    columns = raw_sql(
        url,
        "SELECT table_name, column_name, data_type, is_nullable, column_default"
        " FROM information_schema.columns WHERE table_schema = 'public'"
        " ORDER BY table_name, column_name",
    )
    indexes = raw_sql(
        url,
        "SELECT indexname, indexdef FROM pg_indexes WHERE schemaname = 'public' ORDER BY indexname",
    )
    return [*columns, *indexes]


@pytest.mark.parametrize("start", [1, 2])
def test_upgraded_and_fresh_schemas_are_identical(
    store_url: str, raw_sql, tmp_path, request, start: int
) -> None:
    (_make_version_1 if start == 1 else _make_version_2)(store_url, raw_sql, "t")
    open_store(store_url).close()
    upgraded = _indexes(store_url, raw_sql)
    if _dialect(store_url) == "sqlite":
        fresh_url = f"sqlite://{tmp_path / 'fresh.db'}"
        open_store(fresh_url).close()
        assert _indexes(fresh_url, raw_sql) == upgraded
        schema = (
            "SELECT type, name, sql FROM sqlite_master WHERE name NOT LIKE 'sqlite_%' ORDER BY name"
        )
        assert raw_sql(fresh_url, schema) == raw_sql(store_url, schema)
    else:
        server = request.getfixturevalue("postgres_server")
        fresh_url = server.create_database()
        try:
            open_store(fresh_url).close()
            assert _indexes(fresh_url, raw_sql) == upgraded
            assert _pg_schema(fresh_url, raw_sql) == _pg_schema(store_url, raw_sql)
        finally:
            server.drop_database(fresh_url)
        assert len(upgraded) == 9  # every index of migrations 2 and 4


def test_opening_again_applies_nothing(store_url: str, raw_sql) -> None:
    open_store(store_url).close()
    open_store(store_url).close()
    assert [r[0] for r in raw_sql(store_url, "SELECT version FROM schema_version")] == VERSIONS


def test_a_newer_schema_is_refused(store_url: str, raw_sql) -> None:
    open_store(store_url).close()
    raw_sql(store_url, "INSERT INTO schema_version (version) VALUES (99)")
    with pytest.raises(StoreUnavailable, match=r"schema version 99 .* upgrade icgd"):
        open_store(store_url)


def test_version_3_datasets_keep_their_uploads_and_may_then_be_verifying(
    store_url: str, raw_sql
) -> None:
    """Version 4 rebuilds the SQLite datasets table, which uploads refer to (ON DELETE
    CASCADE): the uploads must survive it, and the new status must be accepted."""
    _make_version_2(store_url, raw_sql, "t")
    raw_sql(store_url, _migration_sql(store_url, "0003_token_lifecycle.sql"), script=True)
    raw_sql(store_url, "INSERT INTO schema_version (version) VALUES (3)")
    with open_store(store_url) as store:
        assert store.schema_version() == LATEST
        assert store.get_upload("up1").offset == 4
        assert [u.id for u in store.list_uploads("ds1")] == ["up1"]
        dataset = store.get_dataset("ds1")
        assert (dataset.status, dataset.verifier_id, dataset.verify_attempt) == ("ready", None, 0)
        store.update_dataset("ds1", "verifying", info={"format": "npy"})
        claimed = store.claim_verification("v1", 30)
        assert (claimed.id, claimed.verifier_id, claimed.verify_attempt) == ("ds1", "v1", 1)
        store.delete_job("job1")
        store.delete_dataset("ds1")  # and goes with its uploads, as before
        assert store.get_upload("up1") is None
