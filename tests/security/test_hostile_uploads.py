"""The hostile-file corpus through the service (issue #10): a real ``icgd serve``, two users.

Alice uploads a good simulated dataset, runs one short job to results and starts a long one.
While it runs, bob uploads every file of ``_corpus.upload_corpus`` with tus, each as its own
dataset: each must end ``invalid`` (or be refused with a 4xx) with a reason that names what
is wrong, shows no server path, no ``Traceback`` and nothing of the planted secret (a file in
the server's storage folder) or of alice's upload (the target of the virtual datasets and
external links); a job on it is refused; ``/healthz`` keeps answering 200. Afterwards alice's
long job is still running and advancing, her finished job's results and previews are byte for
byte what they were, her dataset is still ``ready``; cancelling her long job cancels it. No
request of the whole test gets a 5xx.

Timings are hang guards only (polling with generous deadlines), never assertions.
"""

from __future__ import annotations

import hashlib
import json
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
from _serve import ServeProcess, start_serve

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from _corpus import SECRET_TEXT, HostileFile, assert_nothing_of, plant_secret, upload_corpus
from _service_testkit import checksum, patch, upload

from icgd_core.config import DataConfig
from icgd_core.io import DatasetError, check_values, probe_file
from icgd_core.simulate.writer import write_simulation_h5

SCAN = (8, 8)
SHORT = {"A": 2, "B": 4, "C": 6, "final": 2}
LONG = {"A": 2, "B": 100_000, "C": 100_010, "final": 2}
UPLOADERS = 2  # bob's uploads in flight at once (the server probes 2 at a time by default)
HANG_S = 180.0  # a hang guard for one wait, never a timing assertion


@pytest.fixture(scope="module")
def simulation():
    from icgd_core.simulate import ErrorCase, SimulationParams, simulate

    params = SimulationParams(
        scan_shape=SCAN, detector_px=32, detector_pixel_mrad=3.795, scan_step_A=0.3
    )
    return simulate(ErrorCase.NONE, params, np.random.default_rng(7))


def _config(sim, schedule: dict[str, int]) -> dict:
    config = sim.to_config().model_dump(mode="json")
    config["schedule"] = schedule
    config["calibration"] = {**config["calibration"], "enabled": False}
    return config


def _tokens(storage: Path, *users: str) -> dict[str, str]:
    """A token for each user, written into the storage's job store before the server starts
    (so the server runs with authentication, not in open mode)."""
    from service.settings import Settings
    from worker.store import open_store

    store = open_store(Settings(storage_dir=storage).store_url)
    try:
        return {user: store.create_token(user) for user in users}
    finally:
        store.close()


class _StatusLog:
    """Every HTTP status the test's clients saw (an httpx response hook; thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.server_errors: list[str] = []
        self.count = 0

    def __call__(self, response: httpx.Response) -> None:
        with self._lock:
            self.count += 1
            if response.status_code >= 500:
                request = response.request
                self.server_errors.append(f"{request.method} {request.url} {response.status_code}")


def _client(server: ServeProcess, token: str, log: _StatusLog) -> httpx.Client:
    return httpx.Client(
        base_url=server.url,
        headers={"Authorization": f"Bearer {token}"},
        timeout=60.0,
        event_hooks={"response": [log]},
    )


def _wait_job(c: httpx.Client, job_id: str, until, what: str) -> dict:
    """Poll the job until ``until(doc)``; a failed job or the hang guard fails the test."""
    deadline = time.monotonic() + HANG_S
    while True:
        doc = c.get(f"/v1/jobs/{job_id}").json()
        if until(doc):
            return doc
        assert doc["status"] != "failed", (what, doc["error"])
        assert time.monotonic() < deadline, f"hang guard: {what}; last status {doc}"
        time.sleep(0.1)


def _wait_verdict(c: httpx.Client, dataset_id: str) -> dict:
    """Poll a dataset until it is ready or invalid (every 0.2 s: the server's CPU goes to the
    probes, not to answering polls)."""
    deadline = time.monotonic() + HANG_S
    while (doc := c.get(f"/v1/datasets/{dataset_id}").json())["status"] not in (
        "ready",
        "invalid",
    ):
        assert time.monotonic() < deadline, f"hang guard: dataset still {doc['status']}"
        time.sleep(0.2)
    return doc


def _iterations(doc: dict) -> int:
    """Iterations the job has done, over all its stages."""
    return sum(int(s.get("iteration") or 0) for s in doc["stages"])


def _digests(*folders: Path) -> dict[str, str]:
    """sha256 of every file under ``folders``, by path."""
    out = {}
    for folder in folders:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                out[str(path)] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


@dataclass
class Outcome:
    """What the service did with one hostile file."""

    hostile: HostileFile
    refused_with: int | None  # the 4xx of a refused declaration or PATCH
    status: str | None  # the dataset's final status (none if the declaration was refused)
    reason: str  # the dataset's reason, or the problem's detail
    text: str  # every response body bob got for this file
    job_status: int | None  # POST /v1/jobs on the dataset
    job_text: str
    health: int  # GET /healthz right after


def _try(c: httpx.Client, hostile: HostileFile, sim) -> Outcome:
    """Bob declares and uploads one hostile file with tus, waits for the verdict and, for a
    dataset the probe let through, runs a job on it."""
    body = {
        "name": f"hostile {hostile.kind}",
        "files": [
            {
                "name": hostile.name,
                "size": len(hostile.data),
                "sha256": hashlib.sha256(hostile.data).hexdigest(),
            }
        ],
        "metadata": hostile.metadata,
    }
    texts = []
    r = c.post("/v1/datasets", json=body)
    texts.append(r.text)
    if 400 <= r.status_code < 500:
        health = c.get("/healthz").status_code
        return Outcome(hostile, r.status_code, None, r.json()["detail"], r.text, None, "", health)
    assert r.status_code == 201, (hostile.kind, r.status_code, r.text)
    doc = r.json()
    url = doc["files"][0]["upload_url"]
    chunk = 1 << 20
    for offset in range(0, len(hostile.data), chunk):
        part = hostile.data[offset : offset + chunk]
        r = patch(c, url, offset, part, checksum(part))
        texts.append(r.text)
        if 400 <= r.status_code < 500:  # refused while the bytes stream in
            health = c.get("/healthz").status_code
            text = "\n".join(texts)
            detail = r.json()["detail"]
            return Outcome(hostile, r.status_code, None, detail, text, None, "", health)
        assert r.status_code == 204, (hostile.kind, r.status_code, r.text)
    doc = _wait_verdict(c, doc["id"])
    texts.append(json.dumps(doc))
    r = c.post(
        "/v1/jobs", json={"dataset_id": doc["id"], "config": _config(sim, SHORT)}, timeout=120
    )
    texts.append(r.text)
    job_status, job_text = r.status_code, r.text
    if r.status_code == 201:  # the upload let it through: the job must fail as a user error
        done = _wait_job(
            c, r.json()["id"], lambda d: d["status"] not in ("queued", "running"), hostile.kind
        )
        job_text = json.dumps(done)
        texts.append(job_text)
    health = c.get("/healthz").status_code
    reason = doc["reason"] or ""
    text = "\n".join(texts)
    return Outcome(hostile, None, doc["status"], reason, text, job_status, job_text, health)


def _assert_clean(out: Outcome, storage: Path, secret: Path, victim: Path) -> None:
    """Nothing of the server's paths, the secret or alice's upload in what bob got back."""
    for text in (out.text, out.reason, out.job_text):
        assert str(storage) not in text, (out.hostile.kind, text)
        assert str(storage.resolve()) not in text, (out.hostile.kind, text)
        assert "Traceback" not in text, (out.hostile.kind, text)
        assert str(victim) not in text, (out.hostile.kind, text)
        assert victim.parent.name not in text, (out.hostile.kind, text)  # alice's dataset key
        assert SECRET_TEXT.decode().strip() not in text, (out.hostile.kind, text)
    # the secret's positions (4242.0, 4242.25, ...) printed: in the messages (the documents
    # hold hex digests and ids, where any four digits may appear)
    assert_nothing_of(secret, out.reason)
    assert_nothing_of(secret, _details(out.job_text))


def _details(text: str) -> str:
    """The human-readable messages of a response body (problem detail, errors, reasons)."""
    try:
        doc = json.loads(text)
    except ValueError:
        return text
    if not isinstance(doc, dict):
        return text
    parts = [str(doc.get("detail") or ""), str(doc.get("reason") or "")]
    parts += [str(e.get("msg")) for e in doc.get("errors") or [] if isinstance(e, dict)]
    if isinstance(doc.get("error"), dict):
        parts.append(str(doc["error"].get("detail")))
    return "\n".join(parts)


def test_every_upload_kind_is_refused_by_the_probe_itself(tmp_path):
    """In-process, every variant: each file of the corpus, read with its metadata, is refused
    by the upload's probe or value scan with the phrases the service test expects (so a
    phrase that drifts fails here first, in a second, not after a server run)."""
    secret = plant_secret(tmp_path / "server")
    corpus = upload_corpus(tmp_path / "corpus", secret, every_variant=True)
    assert len(corpus) > len(upload_corpus(tmp_path / "sample", secret))
    for hostile in (h for h in corpus if h.caught_by == "upload"):
        path = tmp_path / "datasets" / hostile.kind / hostile.name
        path.parent.mkdir(parents=True)
        path.write_bytes(hostile.data)
        data = DataConfig.model_validate(hostile.metadata.get("data") or {})
        with pytest.raises(DatasetError) as exc:  # noqa: PT012 (probe, then the value scan)
            probe_file(path, data)
            check_values(path, data)
        for phrase in hostile.phrases:
            assert phrase in str(exc.value), (hostile.kind, phrase, str(exc.value))
        assert_nothing_of(secret, str(exc.value))


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_hostile_uploads_are_refused_and_another_users_job_is_untouched(tmp_path, simulation):
    """The corpus through tus while another user's job runs (see the module's docstring)."""
    sim = simulation
    storage = tmp_path / "storage"
    storage.mkdir()
    tokens = _tokens(storage, "alice", "bob")
    # a secret inside the server's storage folder, beside the upload tree
    secret = plant_secret(storage / "planted")
    log = _StatusLog()
    started = time.monotonic()
    with (
        start_serve(storage, workers=1) as server,
        _client(server, tokens["alice"], log) as alice,
    ):
        # alice: a dataset, a finished job (her stored results), a long job running
        good = write_simulation_h5(sim, tmp_path / "alice.h5")
        ds = upload(alice, {"alice.h5": good.read_bytes()})
        assert ds["status"] == "ready", ds["reason"]
        r = alice.post("/v1/jobs", json={"dataset_id": ds["id"], "config": _config(sim, SHORT)})
        assert r.status_code == 201, r.text
        short = r.json()["id"]
        done = _wait_job(alice, short, lambda d: d["status"] == "succeeded", "alice's short job")
        assert done["links"].get("results"), done
        job_dir = storage / "jobs" / short
        results = _digests(job_dir / "results.zarr", job_dir / "previews")
        assert any("results.zarr" in p for p in results), results
        assert any(p.endswith(".png") for p in results), results
        [victim] = list((storage / "datasets").rglob("alice.h5"))
        upload_digest = hashlib.sha256(victim.read_bytes()).hexdigest()

        r = alice.post("/v1/jobs", json={"dataset_id": ds["id"], "config": _config(sim, LONG)})
        assert r.status_code == 201, r.text
        long = r.json()["id"]
        before = _wait_job(
            alice,
            long,
            lambda d: d["status"] == "running" and _iterations(d) > 0,
            "alice's long job running",
        )

        alice_s = time.monotonic() - started
        # bob: the whole corpus, a few uploads at a time
        corpus = upload_corpus(tmp_path / "corpus", secret, victim=victim)
        with ThreadPoolExecutor(UPLOADERS) as pool:
            clients = [_client(server, tokens["bob"], log) for _ in range(UPLOADERS)]
            free = list(clients)
            local = threading.local()

            def run(hostile: HostileFile) -> Outcome:
                if not hasattr(local, "client"):
                    local.client = free.pop()
                return _try(local.client, hostile, sim)

            try:
                outcomes = list(pool.map(run, corpus))
            finally:
                for c in clients:
                    c.close()

        corpus_s = time.monotonic() - started - alice_s
        refused = 0
        for out in outcomes:
            kind = out.hostile.kind
            assert out.health == 200, (kind, out.health)
            _assert_clean(out, storage, secret, victim)
            if out.refused_with is not None:  # refused at the declaration or a PATCH
                assert 400 <= out.refused_with < 500, (kind, out.refused_with)
            elif out.hostile.caught_by == "upload":
                assert out.status == "invalid", (kind, out.status, out.reason)
                assert out.job_status == 409, (kind, out.job_status, out.job_text)
            else:  # only the job's load can see it
                assert out.status == "ready", (kind, out.status, out.reason)
                if out.job_status == 422:
                    out.reason = json.loads(out.job_text)["detail"]
                else:
                    assert out.job_status == 201, (kind, out.job_status, out.job_text)
                    job = json.loads(out.job_text)
                    assert job["status"] == "failed", (kind, job["status"])
                    assert job["error"]["kind"] == "user_error", (kind, job["error"])
                    out.reason = job["error"]["detail"]
            for phrase in out.hostile.phrases:
                assert phrase in out.reason, (kind, phrase, out.reason)
            refused += 1

        # alice: her long job still runs and advances, her results and upload are intact
        now = alice.get(f"/v1/jobs/{long}").json()
        assert now["status"] == "running", now
        after = _wait_job(
            alice,
            long,
            lambda d: d["status"] != "running" or _iterations(d) > _iterations(before),
            "alice's long job advancing",
        )
        assert after["status"] == "running", after
        assert _iterations(after) > _iterations(before), (before["stages"], after["stages"])
        assert _digests(job_dir / "results.zarr", job_dir / "previews") == results
        assert hashlib.sha256(victim.read_bytes()).hexdigest() == upload_digest
        mine = alice.get("/v1/datasets").json()["items"]
        assert [d["id"] for d in mine] == [ds["id"]], mine  # none of bob's datasets
        assert all(d["status"] == "ready" for d in mine), mine
        assert alice.get(f"/v1/jobs/{short}").json()["status"] == "succeeded"

        r = alice.post(f"/v1/jobs/{long}/cancel")
        assert r.status_code == 202, r.text
        _wait_job(alice, long, lambda d: d["status"] == "cancelled", "alice's long job cancelling")
        assert alice.get("/healthz").status_code == 200
        assert "Traceback" not in server.output(), server.output()[-4000:]

    print(
        f"hostile uploads: {len(corpus)} kinds tried, {refused} refused, "
        f"{len(log.server_errors)} 5xx seen ({log.count} requests; alice's jobs "
        f"{alice_s:.0f} s, the corpus {corpus_s:.0f} s, in all {time.monotonic() - started:.0f} s)"
    )
    assert log.server_errors == [], log.server_errors
    assert refused == len(corpus)
