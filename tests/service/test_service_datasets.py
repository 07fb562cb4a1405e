"""Datasets against a real server: the format probe decides ready/invalid with a reason that
names the problem; server-side files register only from under the allowed roots."""

from __future__ import annotations

import numpy as np
import pytest
from _service_testkit import datacube, h5_bytes, live_server, upload, wait_dataset


def test_valid_hdf5_becomes_ready_with_its_shape(live, tmp_path):
    cube = datacube((4, 5), k=64)
    with live.client() as c:
        doc = upload(c, {"scan.h5": h5_bytes(tmp_path, cube)}, chunk=100_000)
    assert doc["status"] == "ready", doc["reason"]
    info = doc["info"]
    assert info["format"] == "hdf5"
    assert info["shape"] == [4, 5, 64, 64]
    assert info["scan_shape"] == [4, 5]
    assert info["detector_shape"] == [64, 64]
    assert info["pattern_shape"] == [64, 64]
    assert "path" not in doc["files"][0]  # server paths are not shown


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("truncated", "'a.h5': truncated HDF5 file"),
        ("wrong_rank", "rank 2"),
        ("nan", "non-finite"),
        ("scan_mismatch", "needs 16 frames"),
        ("all_zero", "every pattern is zero"),
    ],
)
def test_bad_files_become_invalid_with_the_reason(live, tmp_path, case, expected):
    metadata = {}
    if case == "truncated":
        full = h5_bytes(tmp_path, datacube())
        data = full[: len(full) // 2]
    elif case == "wrong_rank":
        data = h5_bytes(tmp_path, np.ones((64, 64), np.float32))
    elif case == "nan":
        cube = datacube()
        cube[1, 2, 10, 10] = np.nan  # frame 1 * 4 + 2 = 6
        data = h5_bytes(tmp_path, cube)
        expected = "frame 6"
    elif case == "scan_mismatch":
        data = h5_bytes(tmp_path, datacube((3, 5)).reshape(15, 64, 64))
        metadata = {"data": {"scan_shape": [4, 4]}}
    elif case == "all_zero":
        data = h5_bytes(tmp_path, np.zeros((4, 4, 64, 64), np.float32))
    else:
        raise AssertionError(case)
    with live.client() as c:
        doc = upload(c, {"a.h5": data}, metadata=metadata)
    assert doc["status"] == "invalid"
    assert expected in doc["reason"], doc["reason"]
    assert str(live.storage) not in doc["reason"]  # no server paths in what users see
    assert doc["info"] is None


def test_data_hints_are_validated_at_declaration(live):
    with live.client() as c:
        r = c.post(
            "/v1/datasets",
            json={
                "name": "n",
                "files": [{"name": "a.h5", "size": 10, "sha256": "a" * 64}],
                "metadata": {"data": {"scan_shape": [0, 4]}},
            },
        )
    assert r.status_code == 422
    assert r.json()["errors"][0]["loc"][:5] == ["body", "metadata", "data", "scan_shape", 0]


def test_get_list_and_delete(live, tmp_path):
    with live.client() as c:
        doc = upload(c, {"scan.h5": h5_bytes(tmp_path, datacube())})
        assert c.get(f"/v1/datasets/{doc['id']}").json()["status"] == "ready"
        listed = c.get("/v1/datasets", params={"limit": 1})
        assert [d["id"] for d in listed.json()["items"]] == [doc["id"]]
        assert "next" in listed.json()["links"]
        assert c.delete(f"/v1/datasets/{doc['id']}").status_code == 204
        assert c.get(f"/v1/datasets/{doc['id']}").status_code == 404
    assert not list((live.storage / "datasets").rglob("scan.h5"))


def test_server_side_source_inside_the_allowed_root(tmp_path):
    root = tmp_path / "facility"
    (root / "sessions").mkdir(parents=True)
    src = root / "sessions" / "scan.h5"
    src.write_bytes(h5_bytes(tmp_path, datacube()))
    outside = tmp_path / "private.h5"
    outside.write_bytes(b"secret")
    (root / "escape.h5").symlink_to(outside)
    with live_server(tmp_path / "s", allowed_source_roots=[root]) as server, server.client() as c:
        r = c.post("/v1/datasets", json={"name": "n", "source": {"path": str(src)}})
        assert r.status_code == 201, r.text
        doc = wait_dataset(c, r.json()["id"])
        assert doc["status"] == "ready", doc["reason"]
        assert doc["files"][0]["complete"]
        assert doc["files"][0]["upload_url"] is None
        for bad in (str(outside), str(root / "escape.h5"), str(root / ".." / "private.h5")):
            r = c.post("/v1/datasets", json={"name": "n", "source": {"path": bad}})
            assert r.status_code == 403, bad
            assert "source.path" in r.json()["detail"]
        r = c.post("/v1/datasets", json={"name": "n", "source": {"path": "sessions/scan.h5"}})
        assert r.status_code == 422
        assert r.json()["errors"][0]["loc"] == ["body", "source", "path"]
        r = c.post("/v1/datasets", json={"name": "n", "source": {"path": str(root / "nope.h5")}})
        assert r.status_code == 422
        assert "does not exist" in r.json()["detail"]
        # deleting the dataset forgets the file but never deletes it
        assert c.delete(f"/v1/datasets/{doc['id']}").status_code == 204
    assert src.exists()


def test_sources_are_refused_without_allowed_roots(live, tmp_path):
    with live.client() as c:
        r = c.post("/v1/datasets", json={"name": "n", "source": {"path": str(tmp_path)}})
    assert r.status_code == 403
    assert "ICGD_ALLOWED_SOURCE_ROOTS" in r.json()["detail"]
