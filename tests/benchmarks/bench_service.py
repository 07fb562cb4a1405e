"""Service benchmark: tus upload throughput over loopback with the server's RSS growth, and
the latency of ``GET /v1/jobs/{id}`` under concurrent clients while a job runs.

Run: ``python tests/benchmarks/bench_service.py [--size-mb 2048] [--clients 50]``. It starts
``icgd serve`` on a temporary folder (deleted afterwards), uploads ``--size-mb`` of random
bytes (a 64 MiB random block repeated, so the client needs no file) in ``--chunk-mb`` PATCHes
with per-chunk sha256 checksums, samples the server's RSS every 20 ms, then runs a long
reconstruction job and lets ``--clients`` clients poll its status every ``--interval-s``
for ``--duration-s``. The last line is ``upload_MBps=<x> rss_growth_MB=<y> status_p99_ms=<z>``
(targets: ≥ 300 MB/s, < 100 MB, ≤ 20 ms).
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import hashlib
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script: find _serve
from _serve import start_serve

_BLOCK = 64 * 2**20
_PIECE = 2**20
_TUS = {"Tus-Resumable": "1.0.0"}


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


class _RssSampler(threading.Thread):
    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid = pid
        self.peak = _rss_mb(pid)
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.wait(0.02):
            self.peak = max(self.peak, _rss_mb(self.pid))


def _upload_summary(result: dict) -> str:
    """One upload's throughput, times and the server's RSS growth, for the report."""
    return (
        f"{result['MBps']:.0f} MB/s ({result['seconds']:.2f} s; verified "
        f"{result['verified_s']:.2f} s), RSS +{result['rss_growth_MB']:.0f} MB"
    )


def bench_upload(url: str, pid: int, size: int, chunk: int, with_checksum: bool) -> dict:
    block = np.random.default_rng(0).bytes(_BLOCK)
    n_blocks = -(-size // _BLOCK)
    whole = hashlib.sha256()
    for i in range(n_blocks):
        whole.update(block[: min(_BLOCK, size - i * _BLOCK)])

    view = memoryview(block)

    def body(offset: int, length: int):
        # 1 MiB pieces: httpx sends huge single buffers very slowly
        end = offset + length
        while offset < end:
            start = offset % _BLOCK
            take = min(_PIECE, _BLOCK - start, end - offset)
            yield view[start : start + take]
            offset += take

    def chunk_digest(offset: int, length: int) -> str:
        h = hashlib.sha256()
        for part in body(offset, length):
            h.update(part)
        return base64.b64encode(h.digest()).decode()

    with httpx.Client(base_url=url, timeout=600) as c:
        doc = c.post(
            "/v1/datasets",
            json={
                "name": "bench",
                "files": [{"name": "big.bin", "size": size, "sha256": whole.hexdigest()}],
            },
        ).json()
        upload_url = doc["files"][0]["upload_url"]
        digests = (
            {o: chunk_digest(o, min(chunk, size - o)) for o in range(0, size, chunk)}
            if with_checksum
            else {}
        )
        rss0 = _rss_mb(pid)
        sampler = _RssSampler(pid)
        sampler.start()
        t0 = time.perf_counter()
        for offset in range(0, size, chunk):
            length = min(chunk, size - offset)
            headers = {
                **_TUS,
                "Content-Type": "application/offset+octet-stream",
                "Upload-Offset": str(offset),
                "Content-Length": str(length),
            }
            if with_checksum:
                headers["Upload-Checksum"] = f"sha256 {digests[offset]}"
            r = c.patch(upload_url, content=body(offset, length), headers=headers)
            assert r.status_code == 204, r.text
        elapsed = time.perf_counter() - t0
        while (d := c.get(f"/v1/datasets/{doc['id']}").json())["status"] in (
            "uploading",
            "probing",
        ):
            time.sleep(0.02)
        verified = time.perf_counter() - t0
        sampler.done.set()
        sampler.join()
        assert d["files"][0]["complete"], d
        assert "sha256" not in (d["reason"] or ""), d["reason"]  # the whole file verified
        c.delete(f"/v1/datasets/{doc['id']}")
    return {
        "MBps": size / elapsed / 1e6,
        "seconds": elapsed,
        "verified_s": verified,
        "rss_growth_MB": sampler.peak - rss0,
    }


def _dataset_and_config(url: str, tmp: Path) -> tuple[str, dict]:
    from icgd_core.simulate import ErrorCase, SimulationParams, simulate
    from icgd_core.simulate.writer import write_simulation_h5

    params = SimulationParams(
        scan_shape=(16, 16), detector_px=32, detector_pixel_mrad=3.795, scan_step_A=0.3
    )
    sim = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(1))
    data = write_simulation_h5(sim, tmp / "sim.h5").read_bytes()
    with httpx.Client(base_url=url, timeout=60) as c:
        doc = c.post(
            "/v1/datasets",
            json={
                "name": "sim",
                "files": [
                    {
                        "name": "sim.h5",
                        "size": len(data),
                        "sha256": hashlib.sha256(data).hexdigest(),
                    }
                ],
            },
        ).json()
        r = c.patch(
            doc["files"][0]["upload_url"],
            content=data,
            headers={
                **_TUS,
                "Content-Type": "application/offset+octet-stream",
                "Upload-Offset": "0",
            },
        )
        assert r.status_code == 204
        while c.get(f"/v1/datasets/{doc['id']}").json()["status"] != "ready":
            time.sleep(0.05)
    config = sim.to_config().model_dump(mode="json")
    config["schedule"] = {"A": 5, "B": 100000, "C": 100010, "final": 5}
    config["engine"] = {**config["engine"], "workers": 1}
    return doc["id"], config


async def _poll(
    url: str, job_url: str, clients: int, interval_s: float, duration_s: float
) -> list[float]:
    latencies: list[float] = []
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=limits) as c:
        await c.get(job_url)
        stop = time.perf_counter() + duration_s

        async def one(k: int) -> None:
            await asyncio.sleep(interval_s * k / clients)  # spread the clients out
            while time.perf_counter() < stop:
                t = time.perf_counter()
                r = await c.get(job_url)
                latencies.append(time.perf_counter() - t)
                assert r.status_code == 200
                await asyncio.sleep(max(0.0, interval_s - (time.perf_counter() - t)))

        await asyncio.gather(*(one(k) for k in range(clients)))
    return latencies


def bench_status(url: str, tmp: Path, clients: int, interval_s: float, duration_s: float) -> dict:
    dataset_id, config = _dataset_and_config(url, tmp)
    with httpx.Client(base_url=url, timeout=60) as c:
        job = c.post("/v1/jobs", json={"dataset_id": dataset_id, "config": config}).json()
        while c.get(job["links"]["self"]).json()["stage"] not in ("stage2",):
            time.sleep(0.1)
        latencies = asyncio.run(_poll(url, job["links"]["self"], clients, interval_s, duration_s))
        still = c.get(job["links"]["self"]).json()
        c.post(job["links"]["cancel"])
    assert still["status"] == "running", still
    ms = np.array(latencies) * 1e3
    return {
        "requests": len(ms),
        "rps": len(ms) / duration_s,
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size-mb", type=int, default=2048, help="upload size, MiB")
    parser.add_argument("--chunk-mb", type=int, default=256, help="bytes per PATCH, MiB")
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument(
        "--interval-s", type=float, default=0.25, help="each client's polling interval"
    )
    parser.add_argument("--duration-s", type=float, default=10.0)
    parser.add_argument("--tmp", default=None, help="folder for the storage (default: system)")
    args = parser.parse_args()
    size, chunk = args.size_mb * 2**20, args.chunk_mb * 2**20
    tmp = Path(tempfile.mkdtemp(prefix="icgd-bench-", dir=args.tmp))
    free = shutil.disk_usage(tmp).free
    if free < 1.5 * size:
        print(f"need {1.5 * size / 1e9:.1f} GB free in {tmp}, have {free / 1e9:.1f}")
        return 2
    server = start_serve(tmp / "storage", workers=1)
    url, pid = server.url, server.proc.pid
    try:
        plain = bench_upload(url, pid, size, chunk, with_checksum=False)
        print(
            f"upload {size / 2**20:.0f} MiB in {chunk / 2**20:.0f} MiB PATCHes, no checksums: "
            f"{_upload_summary(plain)}",
            flush=True,
        )
        checked = bench_upload(url, pid, size, chunk, with_checksum=True)
        print(f"upload with per-chunk sha256: {_upload_summary(checked)}", flush=True)
        status = bench_status(url, tmp, args.clients, args.interval_s, args.duration_s)
        print(
            f"GET /v1/jobs/{{id}}: {args.clients} clients every {args.interval_s} s for "
            f"{args.duration_s} s while a job runs: {status['requests']} requests "
            f"({status['rps']:.0f}/s), p50 {status['p50_ms']:.1f} ms, p99 "
            f"{status['p99_ms']:.1f} ms, max {status['max_ms']:.1f} ms",
            flush=True,
        )
    except BaseException:
        print(f"icgd serve printed:\n{server.output()[-4000:]}", file=sys.stderr)
        raise
    finally:
        server.stop(timeout_s=90)
        shutil.rmtree(tmp, ignore_errors=True)
    rss = max(plain["rss_growth_MB"], checked["rss_growth_MB"])
    print(
        f"upload_MBps={checked['MBps']:.0f} rss_growth_MB={rss:.0f} "
        f"status_p99_ms={status['p99_ms']:.1f}"
    )
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
