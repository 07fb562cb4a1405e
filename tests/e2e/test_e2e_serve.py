"""The embedded default end to end: ``icgd serve`` as a real process on a temporary folder,
a simulated dataset uploaded with tus in several PATCHes, jobs run by the real worker, results
read back as a zip and as a zarr store over HTTP; cancellation, and a job process killed
with SIGKILL in stage 2 that resumes from its checkpoint."""

from __future__ import annotations

import io
import json
import os
import signal
import sys
import time
import zipfile
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import numpy as np
import pytest
import zarr
from _serve import ServeProcess, start_serve

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from _service_testkit import checksum, declare, patch, read_events, wait_dataset

pytestmark = pytest.mark.slow

STAGES = ["calibration", "stage1", "stage2", "stage3", "stage4"]
SCHEDULE = {"A": 20, "B": 80, "C": 110, "final": 20}  # each stage long enough to be seen


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Iterator[ServeProcess]:
    storage = tmp_path_factory.mktemp("e2e") / "storage"
    with start_serve(storage, workers=1) as server:
        yield server
    assert server.proc.returncode == 0, server.output()


@pytest.fixture(scope="module")
def simulation(tmp_path_factory):
    """A 16 × 16 MoS2-like scan with a mixture of every class of scan error."""
    from icgd_core.simulate import ErrorCase, SimulationParams, simulate
    from icgd_core.simulate.writer import write_simulation_h5

    params = SimulationParams(
        scan_shape=(16, 16), detector_px=32, detector_pixel_mrad=3.795, scan_step_A=0.3
    )
    sim = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(2023))
    path = write_simulation_h5(sim, tmp_path_factory.mktemp("data") / "mos2.h5")
    return sim, path


@pytest.fixture(scope="module")
def dataset(served, simulation) -> dict:
    _, path = simulation
    data = path.read_bytes()
    with httpx.Client(base_url=served.url, timeout=60) as c:
        doc = declare(c, {"mos2.h5": data})
        upload_url = doc["files"][0]["upload_url"]
        chunk = len(data) // 4 + 1
        offsets = []
        for offset in range(0, len(data), chunk):
            part = data[offset : offset + chunk]
            r = patch(c, upload_url, offset, part, checksum(part))
            assert r.status_code == 204, r.text
            offsets.append(int(r.headers["Upload-Offset"]))
        assert len(offsets) >= 4
        assert offsets[-1] == len(data)
        ready = wait_dataset(c, doc["id"])
    assert ready["status"] == "ready", ready["reason"]
    assert ready["info"]["scan_shape"] == [16, 16]
    return ready


def _submit(c: httpx.Client, dataset_id: str, sim, schedule: dict[str, int]) -> dict:
    """A job on the dataset with the simulation's own config and ``schedule``; its document."""
    config = sim.to_config().model_dump(mode="json")
    config["schedule"] = schedule
    config["line"] = {**config["line"], "pieces_every": 15}
    r = c.post("/v1/jobs", json={"dataset_id": dataset_id, "config": config})
    assert r.status_code == 201, r.text
    return r.json()


def _events(c: httpx.Client, url: str) -> list[dict]:
    """The status documents of the job's ``progress`` events, until the stream ends."""
    with c.stream("GET", url, timeout=httpx.Timeout(30, read=300)) as r:
        return [doc for event, doc in read_events(r.iter_lines()) if event == "progress"]


def _wait(c: httpx.Client, url: str, predicate, timeout_s: float = 240) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        doc = c.get(url).json()
        if predicate(doc):
            return doc
        assert time.monotonic() < deadline, f"timed out; last status {doc}"
        assert doc["status"] != "failed", doc["error"]
        time.sleep(0.1)


def _rms_after_translation(positions: np.ndarray, truth: np.ndarray) -> float:
    d = positions - truth
    d -= d.mean(axis=0)
    return float(np.sqrt((d**2).sum(axis=1).mean()))


def test_upload_submit_follow_and_read_results(served, simulation, dataset):
    sim, _ = simulation
    with httpx.Client(base_url=served.url, timeout=60) as c:
        job = _submit(c, dataset["id"], sim, SCHEDULE)
        documents = _events(c, job["links"]["events"])
        final = c.get(job["links"]["self"]).json()
        assert final["status"] == "succeeded", final["error"]
        progress = [d["progress"] for d in documents]
        assert progress == sorted(progress)
        assert progress[-1] == 1.0
        seen = [d["stage"] for d in documents if d["stage"]]
        assert sorted(seen, key=STAGES.index) == seen  # stages advance, never go back
        assert len(set(seen)) >= 2, seen  # progress is written ~1/s: a short stage may pass
        assert len(set(progress)) >= 3, progress
        names = [s["name"] for s in final["stages"]]
        assert [n for n in names if n != "calibration"] == STAGES[1:]
        assert all(s["status"] == "done" and s["started"] for s in final["stages"])
        starts = [s["started"] for s in final["stages"]]
        assert starts == sorted(starts)

        links = final["links"]
        archive = zipfile.ZipFile(io.BytesIO(c.get(links["zip"]).content))
        names = set(archive.namelist())
        assert "results.zarr/zarr.json" in names
        assert {
            f"previews/{n}.png" for n in ("phase", "amplitude", "probe", "positions", "error")
        } <= names
        manifest = c.get(links["results"]).json()
        assert manifest["complete"] is True

    group = zarr.open_group(links["zarr"], mode="r")
    n = 16 * 16
    assert group["positions/final"].shape == (n, 2)
    assert group["positions/nominal"].shape == (n, 2)
    assert group["probe"].shape == (32, 32)
    assert group["object"].ndim == 2
    assert group["object"].dtype == np.complex64
    truth = sim.positions_true_A
    nominal = _rms_after_translation(group["positions/nominal"][:], truth)
    corrected = _rms_after_translation(group["positions/final"][:], truth)
    assert corrected < nominal, (corrected, nominal)


def test_cancel_a_running_job_keeps_partial_results(served, simulation, dataset):
    sim, _ = simulation
    long = {"A": 5, "B": 5000, "C": 5100, "final": 5}
    with httpx.Client(base_url=served.url, timeout=60) as c:
        job = _submit(c, dataset["id"], sim, long)
        _wait(c, job["links"]["self"], lambda d: d["stage"] == "stage2")
        r = c.post(job["links"]["cancel"])
        assert r.status_code == 202
        done = _wait(c, job["links"]["self"], lambda d: d["status"] == "cancelled", 120)
        assert 0 < done["progress"] < 1
        manifest = c.get(done["links"]["results"]).json()
        assert manifest["complete"] is False
        assert {"object", "probe", "positions/final"} <= {a["key"] for a in manifest["arrays"]}


def _child_pids(parent: int) -> list[int]:
    """Processes whose parent is ``parent`` (the job children of the supervisor)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == parent and b"worker.child" in cmdline:
            found.append(int(entry.name))
    return found


def test_killed_job_process_resumes_from_its_checkpoint(served, simulation, dataset):
    sim, _ = simulation
    schedule = {"A": 5, "B": 160, "C": 170, "final": 5}
    with httpx.Client(base_url=served.url, timeout=60) as c:
        job = _submit(c, dataset["id"], sim, schedule)
        checkpoint = served.storage / "jobs" / job["id"] / "checkpoint" / "state.json"
        # past the first checkpoint (every 50 iterations), still in stage 2
        doc = _wait(
            c, job["links"]["self"], lambda d: d["stage"] == "stage2" and checkpoint.exists()
        )
        assert (doc["status"], doc["attempt"]) == ("running", 1)
        children = _child_pids(served.proc.pid)
        assert len(children) == 1
        killed_at = datetime.now(UTC)
        os.kill(children[0], signal.SIGKILL)  # kill -9, or the kernel's OOM killer
        saved_at = json.loads(checkpoint.read_text())["next_iteration"]  # nothing writes now
        assert schedule["A"] < saved_at < schedule["B"]

        resumed = []  # status documents written by the second attempt's own iterations
        while (doc := c.get(job["links"]["self"]).json())["status"] in ("queued", "running"):
            assert datetime.now(UTC) - killed_at < timedelta(seconds=300), doc
            if doc["attempt"] == 2 and ": iteration " in (doc["message"] or ""):
                resumed.append(doc)
            time.sleep(0.05)
        assert doc["status"] == "succeeded", doc["error"]
        assert doc["attempt"] == 2  # the job table counts the lost attempt

    logs = served.storage / "jobs" / job["id"] / "logs"
    assert "resuming from the checkpoint at iteration" not in (logs / "attempt-1.log").read_text()
    assert (
        f"resuming from the checkpoint at iteration {saved_at}"
        in (logs / "attempt-2.log").read_text()
    )
    # Attempt 2 never ran stage 1 again nor an iteration of stage 2 before the checkpoint.
    assert resumed, "no progress of the second attempt was seen"
    assert {d["stage"] for d in resumed} <= {"stage2", "stage3", "stage4"}
    stage2_done = [s["iteration"] for d in resumed for s in d["stages"] if s["name"] == "stage2"]
    assert min(stage2_done) >= saved_at - schedule["A"]
    stages = {s["name"]: s for s in doc["stages"]}
    assert _when(stages["stage1"]["finished"]) < killed_at  # its history is attempt 1's
    assert _when(stages["stage2"]["started"]) < killed_at
    assert all(s["status"] == "done" for s in doc["stages"])
    assert doc["progress"] == 1.0


def _when(iso: str) -> datetime:
    return datetime.fromisoformat(iso)
