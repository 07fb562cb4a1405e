"""Declared sizes are checked against the per-file, per-user and per-server limits before a
dataset exists (and before any byte is read); registering a server-side folder is bounded."""

from __future__ import annotations

import hashlib
import os

import pytest
from _service_testkit import live_server


def _files(*sizes: int) -> list[dict]:
    """The first file holds the data, the others travel with it (companions)."""
    return [
        {
            "name": f"f{i}.bin",
            "size": size,
            "sha256": hashlib.sha256(b"").hexdigest(),
            "role": "data" if i == 0 else "companion",
        }
        for i, size in enumerate(sizes)
    ]


def _create(client, *sizes: int):
    return client.post("/v1/datasets", json={"name": "n", "files": _files(*sizes)})


def test_per_user_and_per_server_totals(tmp_path):
    tokens = {"alice": "", "bob": ""}
    with (
        live_server(
            tmp_path / "s", tokens=tokens, max_user_bytes=1000, max_storage_bytes=1500
        ) as server,
        server.client(tokens["alice"]) as alice,
        server.client(tokens["bob"]) as bob,
    ):
        assert _create(alice, 400, 200).status_code == 201
        r = _create(alice, 401)
        assert r.status_code == 413, r.text
        assert "ICGD_MAX_USER_BYTES" in r.json()["detail"]
        assert "1000" in r.json()["detail"]
        assert _create(alice, 400).status_code == 201  # exactly at the limit
        assert _create(bob, 400).status_code == 201  # another user's own total
        r = _create(bob, 101)  # 1000 + 400 + 101 > 1500
        assert r.status_code == 507, r.text
        assert "ICGD_MAX_STORAGE_BYTES" in r.json()["detail"]
        assert r.headers["content-type"].startswith("application/problem+json")
        assert len(bob.get("/v1/datasets").json()["items"]) == 1
        # deleting frees the quota
        first = alice.get("/v1/datasets").json()["items"][-1]
        assert alice.delete(f"/v1/datasets/{first['id']}").status_code == 204
        assert _create(bob, 101).status_code == 201


def test_per_file_limit_names_the_setting(tmp_path):
    with live_server(tmp_path / "s", max_upload_bytes=100) as server, server.client() as c:
        r = _create(c, 10, 101)
        assert r.status_code == 413
        assert "files.1.size" in r.json()["detail"]
        assert "ICGD_MAX_UPLOAD_BYTES" in r.json()["detail"]


@pytest.fixture
def root(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    return root


def _register(client, path):
    return client.post("/v1/datasets", json={"name": "n", "source": {"path": str(path)}})


def test_registered_sources_count_against_the_limits(tmp_path, root):
    (root / "big.npy").write_bytes(b"\0" * 2000)
    (root / "small.npy").write_bytes(b"\0" * 600)
    settings = {"allowed_source_roots": [root], "max_upload_bytes": 1500, "max_user_bytes": 1000}
    with live_server(tmp_path / "s", **settings) as server, server.client() as c:
        r = _register(c, root / "big.npy")
        assert r.status_code == 413
        assert "source.path" in r.json()["detail"]
        assert "ICGD_MAX_UPLOAD_BYTES" in r.json()["detail"]
        assert _register(c, root / "small.npy").status_code == 201
        r = _register(c, root / "small.npy")
        assert r.status_code == 413
        assert "ICGD_MAX_USER_BYTES" in r.json()["detail"]


def test_a_folder_with_too_many_entries_is_refused(tmp_path, root):
    store = root / "scan.zarr"
    (store / "c").mkdir(parents=True)
    for i in range(12):
        (store / "c" / str(i)).write_bytes(b"x")
    with (
        live_server(tmp_path / "s", allowed_source_roots=[root], max_source_entries=10) as server,
        server.client() as c,
    ):
        r = _register(c, store)
        assert r.status_code == 413, r.text
        assert "ICGD_MAX_SOURCE_ENTRIES" in r.json()["detail"]
        assert c.get("/v1/datasets").json()["items"] == []


def test_symlinks_out_of_the_roots_are_refused_by_name(tmp_path, root):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret").write_bytes(b"s" * 5000)
    store = root / "scan.zarr"
    (store / "c").mkdir(parents=True)
    (store / "zarr.json").write_text("{}")
    os.symlink(outside / "secret", store / "c" / "0")
    with live_server(tmp_path / "s", allowed_source_roots=[root]) as server, server.client() as c:
        r = _register(c, store)
        assert r.status_code == 403, r.text
        detail = r.json()["detail"]
        assert "c/0" in detail
        assert "symbolic link" in detail
        assert str(outside) not in detail


def test_symlinked_folders_inside_the_roots_are_not_walked(tmp_path, root):
    store = root / "scan.zarr"
    store.mkdir()
    (store / "zarr.json").write_text("{}")
    os.symlink(root, store / "loop")  # walking it would never end
    with (
        live_server(tmp_path / "s", allowed_source_roots=[root], max_source_entries=10) as server,
        server.client() as c,
    ):
        r = _register(c, store)
        assert r.status_code == 201, r.text
        assert r.json()["files"][0]["size"] == 2


def test_the_servers_own_storage_is_never_registered(tmp_path):
    # An administrator who allows a folder above the storage must not expose other users'
    # uploads, results or the job store to whoever registers a path in there.
    with (
        live_server(tmp_path / "s", allowed_source_roots=[tmp_path]) as server,
        server.client() as c,
    ):
        for target in (server.storage, server.storage / "icgd.db", tmp_path):
            r = _register(c, target)
            assert r.status_code == 403, (target, r.text)
            assert "own storage" in r.json()["detail"]
        assert c.get("/v1/datasets").json()["items"] == []
