"""Helpers of the service tests: a real uvicorn server on loopback, tus requests, datasets."""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import socket
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import httpx
import numpy as np
import uvicorn

from service.app import create_app
from service.settings import Settings
from worker.store import JobStore, open_store

TUS = {"Tus-Resumable": "1.0.0"}
OCTETS = "application/offset+octet-stream"


@dataclass
class LiveServer:
    """A running server: its URL, storage folder and a store connection of the test's own."""

    url: str
    storage: Path
    store: JobStore
    settings: Settings

    def client(self, token: str | None = None, **kwargs: Any) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30.0, **kwargs)


@contextmanager
def _verifier(config: Settings) -> Iterator[None]:
    """A worker's verify step (a real ``Verifier`` on the server's store, in a thread) while
    the block runs, bounded by the server's probe limits as ``icgd serve`` bounds it."""
    from worker.verify import Verifier, VerifySettings

    settings = VerifySettings(
        poll_s=0.05,
        cpu_s=config.probe_cpu_s,
        memory_bytes=config.probe_memory_bytes,
        wall_s=config.probe_wall_s,
    )
    stop = threading.Event()
    store = open_store(config.store_url)
    thread = threading.Thread(
        target=Verifier(store, "test-verifier", settings).run, args=(stop,), daemon=True
    )
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(60)
        store.close()


@contextmanager
def live_server(
    storage: Path, tokens: dict[str, str] | None = None, *, verifier: bool = True, **settings: Any
) -> Iterator[LiveServer]:
    """Serve a new app with uvicorn on a free loopback port; ``tokens`` (name → user) are
    filled with tokens created in the store before the server starts. With ``verifier``, a
    worker's verify step runs beside it, so uploads go on from ``verifying`` to ``ready``
    (or ``invalid``) as with ``icgd serve``."""
    storage.mkdir(parents=True, exist_ok=True)
    config = Settings(storage_dir=storage, **settings)
    store = open_store(config.store_url)
    if tokens is not None:
        for name in list(tokens):
            tokens[name] = store.create_token(name)
    # IPPROTO_TCP explicitly: asyncio sets TCP_NODELAY only on sockets that say so
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(config), log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the test server did not start")
        time.sleep(0.01)
    try:
        with _verifier(config) if verifier else contextlib.nullcontext():
            yield LiveServer(f"http://127.0.0.1:{port}", storage, store, config)
    finally:
        server.should_exit = True
        thread.join(timeout=20)
        sock.close()
        store.close()


def b64(digest: bytes) -> str:
    return base64.b64encode(digest).decode()


def checksum(data: bytes, algorithm: str = "sha256") -> str:
    return f"{algorithm} {b64(hashlib.new(algorithm, data).digest())}"


def patch(
    client: httpx.Client,
    url: str,
    offset: int,
    body: Any,
    checksum_header: str | None = None,
    **headers: str,
) -> httpx.Response:
    h = {**TUS, "Content-Type": OCTETS, "Upload-Offset": str(offset), **headers}
    if checksum_header:
        h["Upload-Checksum"] = checksum_header
    return client.patch(url, content=body, headers=h)


def head_offset(client: httpx.Client, url: str) -> int:
    response = client.head(url, headers=TUS)
    assert response.status_code == 200, response.text
    return int(response.headers["Upload-Offset"])


def declare(
    client: httpx.Client, files: dict[str, bytes], metadata: dict | None = None, name: str = "test"
) -> dict:
    """POST /v1/datasets for in-memory files; the created document."""
    body = {
        "name": name,
        "files": [
            {"name": n, "size": len(d), "sha256": hashlib.sha256(d).hexdigest()}
            for n, d in files.items()
        ],
        "metadata": metadata or {},
    }
    response = client.post("/v1/datasets", json=body)
    assert response.status_code == 201, response.text
    return response.json()


def upload(
    client: httpx.Client,
    files: dict[str, bytes],
    metadata: dict | None = None,
    chunk: int = 1 << 20,
) -> dict:
    """Declare and upload ``files`` with per-chunk sha256 checksums; the dataset document
    once the server has verified and probed it."""
    doc = declare(client, files, metadata)
    for entry in doc["files"]:
        data = files[entry["name"]]
        for offset in range(0, len(data), chunk):
            part = data[offset : offset + chunk]
            r = patch(client, entry["upload_url"], offset, part, checksum(part))
            assert r.status_code == 204, r.text
            assert int(r.headers["Upload-Offset"]) == offset + len(part)
    return wait_dataset(client, doc["id"])


def wait_dataset(
    client: httpx.Client,
    dataset_id: str,
    timeout_s: float = 30.0,
    until: tuple[str, ...] = ("ready", "invalid"),
) -> dict:
    """Poll a dataset until its status is one of ``until``: by default ready or invalid
    (``probing`` and ``verifying`` are not yet: a worker's value scan comes last)."""
    deadline = time.monotonic() + timeout_s
    while True:
        doc = client.get(f"/v1/datasets/{dataset_id}").json()
        if doc["status"] in until:
            return doc
        assert time.monotonic() < deadline, f"dataset still {doc['status']}"
        time.sleep(0.05)


def read_events(lines: Iterable[str]) -> list[tuple[str, Any]]:
    """The Server-Sent Events in the lines of a ``text/event-stream`` body: (event name, its
    JSON data), in order."""
    events, event, data = [], None, []
    for line in lines:
        if line.startswith("event:"):
            event = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].strip())
        elif line == "" and event:
            events.append((event, json.loads("".join(data))))
            event, data = None, []
    return events


# -- datasets ------------------------------------------------------------------------------


def datacube(scan: tuple[int, int] = (4, 4), k: int = 64, seed: int = 0) -> np.ndarray:
    """A small positive float32 datacube (scan_y, scan_x, det_y, det_x)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(0.1, 1.0, size=(*scan, k, k)).astype(np.float32)


def h5_bytes(tmp: Path, array: np.ndarray, name: str = "datacube") -> bytes:
    """An HDF5 file holding ``array`` at ``name``, as bytes."""
    path = tmp / f"{hashlib.sha1(array.tobytes()).hexdigest()[:8]}-{name}.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset(name, data=array)
    data = path.read_bytes()
    path.unlink()
    return data


def example_config(**changes: Any) -> dict:
    """The example config (80 kV, 30 mrad, fits a 64-pixel detector) as JSON, with a short
    schedule; ``changes`` are merged into the top-level sections."""
    from icgd_core.config import example_config as core_example

    config = core_example().model_dump(mode="json")
    config["schedule"] = {"A": 1, "B": 2, "C": 3, "final": 1}
    for section, value in changes.items():
        if isinstance(value, dict) and isinstance(config.get(section), dict):
            config[section] = {**config[section], **value}
        else:
            config[section] = value
    return config


# -- the worker's side, through the real job store and the real results writer ---------------


def ready_dataset(client: httpx.Client, tmp: Path, scan: tuple[int, int] = (4, 4)) -> dict:
    """Upload a small valid HDF5 datacube; the ready dataset document."""
    doc = upload(client, {"scan.h5": h5_bytes(tmp, datacube(scan))})
    assert doc["status"] == "ready", doc["reason"]
    return doc


def submit(client: httpx.Client, dataset_id: str, **config_changes: Any) -> dict:
    r = client.post(
        "/v1/jobs", json={"dataset_id": dataset_id, "config": example_config(**config_changes)}
    )
    assert r.status_code == 201, r.text
    return r.json()


def write_job_results(storage: Path, job_id: str, seed: int = 0) -> tuple[Path, dict]:
    """Write a small results group (and previews) where a worker would; the arrays."""
    from icgd_core.results import write_results
    from icgd_core.workflow_types import ReconstructionResult, RunLog

    rng = np.random.default_rng(seed)
    n = 16
    arrays = {
        "object": (rng.normal(size=(40, 40)) + 1j * rng.normal(size=(40, 40))).astype(np.complex64),
        "probe": (rng.normal(size=(16, 16)) + 1j).astype(np.complex64),
        "positions/nominal": rng.normal(size=(n, 2)),
        "positions/final": rng.normal(size=(n, 2)),
    }
    result = ReconstructionResult(
        object=arrays["object"],
        probe=arrays["probe"],
        object_origin_A=np.zeros(2),
        pixel_size_A=0.34,
        positions_nominal_A=arrays["positions/nominal"],
        positions_calibrated_A=arrays["positions/nominal"],
        positions_final_A=arrays["positions/final"],
        log=RunLog(shifts={"affine": np.zeros((n, 2))}, error=(1.0, 0.5),
                   position_update_rms_A=(0.0, 0.1)),
        calibration=None,
        k_cut_invA=None,
        config_json="{}",
        completed=True,
        stage="stage4",
        iteration=2,
    )
    job_dir = storage / "jobs" / job_id
    path = write_results(result, job_dir / "results.zarr")
    previews = job_dir / "previews"
    previews.mkdir(parents=True, exist_ok=True)
    _write_png(previews / "phase.png", rng)
    return path, arrays


def _write_png(path: Path, rng: np.random.Generator) -> None:
    from PIL import Image

    Image.fromarray(rng.integers(0, 255, size=(8, 8), dtype=np.uint8)).save(path)


def run_as_worker(store: JobStore, job_id: str, storage: Path, worker_id: str = "w1") -> dict:
    """Claim the job, report progress once, write results and finish it; the arrays."""
    job = store.claim(worker_id, lease_s=30)
    assert job is not None
    assert job.id == job_id
    store.heartbeat(
        job_id,
        worker_id,
        30,
        progress={"progress": 0.5, "stage": "stage2", "stages": [], "message": "half"},
    )
    path, arrays = write_job_results(storage, job_id)
    store.finish(job_id, worker_id, str(path))
    return arrays
