"""Jobs against a real server: validation before a job exists, the status document with its
ETag, paging, cancel and delete, and progress as Server-Sent Events. The worker's side is
played through the real job store."""

from __future__ import annotations

import json
import threading
import time

import pytest
from _service_testkit import (
    datacube,
    declare,
    example_config,
    h5_bytes,
    live_server,
    read_events,
    ready_dataset,
    submit,
    upload,
)

from worker.progress import ProgressTracker, StageSpec


@pytest.fixture
def dataset(live, tmp_path) -> dict:
    with live.client() as c:
        return ready_dataset(c, tmp_path)


def test_create_and_get_with_etag(live, dataset):
    with live.client() as c:
        r = c.post(
            "/v1/jobs",
            json={
                "dataset_id": dataset["id"],
                "config": example_config(),
                "labels": {"sample": "MoS2"},
            },
        )
        assert r.status_code == 201, r.text
        job = r.json()
        assert r.headers["Location"] == job["links"]["self"]
        assert job["status"] == "queued"
        assert job["progress"] == 0.0
        assert job["attempt"] == 0
        assert job["labels"] == {"sample": "MoS2"}
        assert job["config"]["schedule"].items() >= {"A": 1, "B": 2, "C": 3, "final": 1}.items()
        assert job["config"]["schedule"]["stopping"] == "fixed"  # a default filled in
        assert job["config"]["engine"]["alpha"] == 1.0  # stored complete, defaults filled in
        first = c.get(r.headers["Location"])
        etag = first.headers["ETag"]
        again = c.get(r.headers["Location"], headers={"If-None-Match": etag})
        assert again.status_code == 304
        assert again.content == b""
        assert again.headers["ETag"] == etag
        live.store.claim("w1", 30)
        live.store.heartbeat(job["id"], "w1", 30, progress={"progress": 0.25, "stage": "stage1"})
        changed = c.get(r.headers["Location"], headers={"If-None-Match": etag})
        assert changed.status_code == 200
        assert changed.headers["ETag"] != etag
        doc = changed.json()
        assert doc["status"] == "running"
        assert doc["progress"] == 0.25
        assert doc["stage"] == "stage1"


@pytest.mark.parametrize(
    ("changes", "loc", "words"),
    [
        ({"schedule": {"A": 5, "B": 2}}, ["body", "config", "schedule"], "schedule.B"),
        ({"engine": {"alpah": 1.0}}, ["body", "config", "engine", "alpah"], "not permitted"),
        (
            {"experiment": {"energy_eV": 10}},
            ["body", "config", "experiment", "energy_eV"],
            "greater than or equal to 1000",
        ),
        (
            {"experiment": {"semiangle_mrad": 80}},
            ["body", "config", "experiment", "semiangle_mrad"],
            "does not fit",
        ),
        ({"data": {"scan_shape": [3, 3]}}, ["body", "config", "data"], "needs 9 frames"),
    ],
)
def test_invalid_config_is_422_naming_the_field(live, dataset, changes, loc, words):
    with live.client() as c:
        r = c.post(
            "/v1/jobs", json={"dataset_id": dataset["id"], "config": example_config(**changes)}
        )
        assert r.status_code == 422, r.text
        assert r.headers["content-type"] == "application/problem+json"
        problem = r.json()
        assert problem["status"] == 422
        assert problem["errors"][0]["loc"][: len(loc)] == loc
        assert words in problem["detail"]
        assert c.get("/v1/jobs").json()["total"] == 0  # no job exists


def test_nan_in_config_is_422(live, dataset):
    config = example_config()
    config["engine"]["alpha"] = "NaNPLACEHOLDER"
    body = json.dumps({"dataset_id": dataset["id"], "config": config})
    body = body.replace('"NaNPLACEHOLDER"', "NaN")
    with live.client() as c:
        r = c.post("/v1/jobs", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    assert r.json()["errors"][0]["loc"] == ["body", "config", "engine", "alpha"]


def test_dataset_not_ready_is_409_and_unknown_is_404(live):
    with live.client() as c:
        doc = declare(c, {"a.h5": b"12345"})
        r = c.post("/v1/jobs", json={"dataset_id": doc["id"], "config": example_config()})
        assert r.status_code == 409
        assert "uploading" in r.json()["detail"]
        r = c.post("/v1/jobs", json={"dataset_id": "nope", "config": example_config()})
        assert r.status_code == 404


def test_paging_and_status_filter(live, dataset):
    with live.client() as c:
        ids = [submit(c, dataset["id"])["id"] for _ in range(5)]
        c.post(f"/v1/jobs/{ids[0]}/cancel")
        seen, url = [], "/v1/jobs?limit=2"
        while url:
            page = c.get(url)
            body = page.json()
            assert body["total"] == 5
            assert len(body["items"]) <= 2
            seen += [j["id"] for j in body["items"]]
            url = body["links"].get("next")
            if url:
                assert f'<{url}>; rel="next"' in page.headers["Link"]
        assert seen == ids[::-1]  # newest first, each once
        cancelled = c.get("/v1/jobs", params={"status": "cancelled"}).json()
        assert [j["id"] for j in cancelled["items"]] == [ids[0]]
        assert cancelled["total"] == 1
        assert c.get("/v1/jobs", params={"limit": 0}).status_code == 422
        assert c.get("/v1/jobs", params={"status": "bogus"}).status_code == 422


def test_cancel_and_delete(live, dataset):
    with live.client() as c:
        queued = submit(c, dataset["id"])
        r = c.post(f"/v1/jobs/{queued['id']}/cancel")
        assert r.status_code == 202
        assert r.json()["status"] == "cancelled"
        running = submit(c, dataset["id"])
        assert live.store.claim("w1", 30).id == running["id"]
        r = c.post(f"/v1/jobs/{running['id']}/cancel")
        assert r.status_code == 202
        assert r.json()["status"] == "running"
        assert r.json()["cancel_requested"] is True
        r = c.delete(f"/v1/jobs/{running['id']}")
        assert r.status_code == 409
        assert "cancel" in r.json()["detail"]
        live.store.mark_cancelled(running["id"], "w1")
        job_dir = live.storage / "jobs" / running["id"]
        (job_dir / "checkpoint").mkdir(parents=True)
        assert c.delete(f"/v1/jobs/{running['id']}").status_code == 204
        assert not job_dir.exists()
        assert c.get(f"/v1/jobs/{running['id']}").status_code == 404
        done = submit(c, dataset["id"])
        live.store.claim("w1", 30)
        live.store.finish(done["id"], "w1", str(live.storage / "jobs" / done["id"]))
        r = c.post(f"/v1/jobs/{done['id']}/cancel")
        assert r.status_code == 409
        assert "succeeded" in r.json()["detail"]


def test_events_stream_progress_until_terminal(tmp_path):
    stages = [StageSpec("stage1", "stage 1", 3), StageSpec("stage2", "stage 2", 3)]
    with live_server(tmp_path / "s", events_poll_s=0.03) as live, live.client() as c:
        job = submit(c, ready_dataset(c, tmp_path)["id"])
        assert live.store.claim("w1", 30).id == job["id"]

        def worker():
            tracker = ProgressTracker(stages, 6)
            it = 0
            for spec in stages:
                for i in range(1, spec.iterations_total + 1):
                    tracker.report(spec.name, i, it, 0.1 / (it + 1), 0.01)
                    it += 1
                    live.store.heartbeat(job["id"], "w1", 30, progress=tracker.document())
                    time.sleep(0.2)
            tracker.complete()
            live.store.heartbeat(job["id"], "w1", 30, progress=tracker.document())
            live.store.finish(job["id"], "w1", str(live.storage / "jobs" / job["id"]))

        t = threading.Thread(target=worker)
        t.start()
        with c.stream("GET", job["links"]["events"]) as r:
            assert r.status_code == 200
            assert r.headers["content-type"].startswith("text/event-stream")
            events = read_events(r.iter_lines())
        t.join()
    kinds = [k for k, _ in events]
    assert kinds[-1] == "end"
    assert events[-1][1]["status"] == "succeeded"
    progress = [d for k, d in events if k == "progress"]
    values = [d["progress"] for d in progress]
    assert values == sorted(values)
    assert values[-1] == 1.0
    assert len(set(values)) >= 4  # it saw the progress advance, not just the end
    named = [d["stage"] for d in progress if d["stage"]]
    assert named.index("stage1") < named.index("stage2")
    keys = [json.dumps({k: v for k, v in d.items() if k != "updated"}) for d in progress]
    assert len(keys) == len(set(keys))  # one event per change, no repeats


def test_a_frame_stack_reads_its_scan_shape_from_the_dataset(live, tmp_path):
    stack = datacube((3, 5)).reshape(15, 64, 64)
    with live.client() as c:
        doc = upload(
            c, {"stack.h5": h5_bytes(tmp_path, stack)}, metadata={"data": {"scan_shape": [3, 5]}}
        )
        assert doc["status"] == "ready", doc["reason"]
        assert doc["info"]["scan_shape"] == [3, 5]
        config = example_config()
        del config["data"]  # taken from the dataset
        r = c.post("/v1/jobs", json={"dataset_id": doc["id"], "config": config})
        assert r.status_code == 201, r.text
        assert r.json()["config"]["data"]["scan_shape"] == [3, 5]
        config["data"] = {"scan_shape": [5, 3]}  # a data section of its own wins
        r = c.post("/v1/jobs", json={"dataset_id": doc["id"], "config": config})
        assert r.status_code == 201
        assert r.json()["config"]["data"]["scan_shape"] == [5, 3]
        config["data"] = {}  # explicitly no scan shape: a frame stack cannot be read so
        r = c.post("/v1/jobs", json={"dataset_id": doc["id"], "config": config})
        assert r.status_code == 422
        assert r.json()["errors"][0]["loc"] == ["body", "config", "data", "scan_shape"]
        assert "stack of 15 frames" in r.json()["detail"]


@pytest.mark.parametrize("step", [50.0, 10000.0])
def test_a_scan_step_without_overlap_is_422_naming_the_step(live, dataset, step):
    """Both reported cases: 10000 Å (a 2 TiB object) and 50 Å (NaN), the probe being ≈ 3.4 Å
    across in its 22 Å window (80 kV, 30 mrad, in focus)."""
    with live.client() as c:
        r = c.post(
            "/v1/jobs",
            json={
                "dataset_id": dataset["id"],
                "config": example_config(experiment={"scan_step_A": step}),
            },
        )
        assert r.status_code == 422, r.text
        error = r.json()["errors"][0]
        assert error["loc"] == ["body", "config", "experiment", "scan_step_A"]
        assert "probe's diameter (≈ 3.40 Å" in error["msg"]
        assert "overlapping illumination" in error["msg"]
        assert c.get("/v1/jobs").json()["total"] == 0
        ok = example_config(experiment={"scan_step_A": 3.0})  # below the diameter: accepted
        assert c.post("/v1/jobs", json={"dataset_id": dataset["id"], "config": ok}).is_success


def test_a_disc_larger_than_the_detector_is_422_naming_the_semiangle(live, dataset):
    """The bright-field disc's radius grows with the semi-angle; on the 64-pixel detector it
    fits below 32 px. Just above that limit the geometry check refuses the config at
    ``experiment.semiangle_mrad``; just below it the job is accepted."""
    from icgd_core.physics import aperture_radius_px, detector_pixel_invA

    exp = example_config()["experiment"]
    pixel_invA = detector_pixel_invA(exp["energy_eV"], pixel_mrad=exp["detector_pixel_mrad"])
    radius_px = aperture_radius_px(exp["energy_eV"], exp["semiangle_mrad"], pixel_invA)
    limit_mrad = exp["semiangle_mrad"] * 32.0 / radius_px  # radius ∝ semi-angle
    with live.client() as c:
        too_wide = example_config(experiment={"semiangle_mrad": 1.02 * limit_mrad})
        r = c.post("/v1/jobs", json={"dataset_id": dataset["id"], "config": too_wide})
        assert r.status_code == 422, r.text
        error = r.json()["errors"][0]
        assert error["loc"] == ["body", "config", "experiment", "semiangle_mrad"]
        assert error["type"] == "config_error"
        assert "does not fit the 64-pixel detector" in error["msg"]
        assert c.get("/v1/jobs").json()["total"] == 0
        fits = example_config(experiment={"semiangle_mrad": 0.98 * limit_mrad})
        assert c.post("/v1/jobs", json={"dataset_id": dataset["id"], "config": fits}).is_success


def test_a_job_that_cannot_fit_in_memory_is_422_naming_the_field(tmp_path):
    # 280 MiB: the 4x4 job fits on the detector grid (262 MiB estimated); at upsample 4 its
    # 256-px windows' batch buffers and finer object do not (297 MiB)
    with live_server(tmp_path / "s", max_job_memory_bytes=280 * 2**20) as live, live.client() as c:
        dataset_id = ready_dataset(c, tmp_path)["id"]
        submit(c, dataset_id)
        config = example_config(engine={"upsample": 4})
        r = c.post("/v1/jobs", json={"dataset_id": dataset_id, "config": config})
        assert r.status_code == 422, r.text
        error = r.json()["errors"][0]
        assert error["loc"] == ["body", "config", "engine", "upsample"]
        assert "a job may use at most 0.273 GiB here" in error["msg"]
        assert c.get("/v1/jobs").json()["total"] == 1


def test_labels_are_bounded_in_size(live, dataset):
    from service.limits import MAX_LABELS_BYTES

    labels = {f"k{i}": "x" * 600 for i in range(30)}  # 30 keys (≤ 32) but ~18 KiB
    with live.client() as c:
        body = {"dataset_id": dataset["id"], "config": example_config(), "labels": labels}
        r = c.post("/v1/jobs", json=body)
        assert r.status_code == 422, r.text
        assert r.json()["errors"][0]["loc"] == ["body", "labels"]
        assert f"at most {MAX_LABELS_BYTES}" in r.json()["detail"]
        body["labels"] = {f"k{i}": "x" * 400 for i in range(30)}  # ~12 KiB: fine
        assert c.post("/v1/jobs", json=body).status_code == 201


def test_paging_offset_is_bounded(live):
    from service.limits import MAX_PAGE_OFFSET

    with live.client() as c:
        for offset in (2**63, MAX_PAGE_OFFSET + 1):
            r = c.get("/v1/jobs", params={"offset": offset})
            assert r.status_code == 422, r.text
            assert r.json()["errors"][0]["loc"] == ["query", "offset"]
        r = c.get("/v1/jobs", params={"offset": MAX_PAGE_OFFSET})
        assert r.status_code == 200
        assert r.json()["items"] == []
        schema = c.get("/openapi.json").json()["paths"]["/v1/jobs"]["get"]["parameters"]
        offset = next(p for p in schema if p["name"] == "offset")
        assert offset["schema"]["maximum"] == MAX_PAGE_OFFSET
