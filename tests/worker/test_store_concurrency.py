"""Claims stay exclusive when 8 processes claim from the same queue at once."""

from __future__ import annotations

import multiprocessing
import queue
import time

from worker.store import JobStatus, open_store

N_PROCESSES = 8
N_JOBS = 64


def _claim_loop(url: str, name: str, barrier, results) -> None:
    """Child process: claim, record and finish jobs until the queue is empty."""
    store = open_store(url)
    claimed = []
    try:
        barrier.wait(60)
        while (job := store.claim(name, 60)) is not None:
            claimed.append((job.id, job.attempt))
            time.sleep(0.005)  # a little work between claim and finish, as a real worker does
            store.finish(job.id, name, f"/results/{job.id}")
    finally:
        store.close()
        results.put((name, claimed))


def test_eight_claimer_processes_claim_every_job_exactly_once(store, store_url) -> None:
    dataset = store.create_dataset("alice", "scan", [{"name": "a", "size": 1, "sha256": None}])
    ids = [store.create_job("alice", dataset.id, {"n": n}).id for n in range(N_JOBS)]
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(N_PROCESSES)
    results = ctx.Queue()
    procs = [
        ctx.Process(target=_claim_loop, args=(store_url, f"w{i}", barrier, results))
        for i in range(N_PROCESSES)
    ]
    for p in procs:
        p.start()
    by_worker: dict[str, list] = {}
    deadline = time.monotonic() + 120
    while len(by_worker) < N_PROCESSES and time.monotonic() < deadline:
        try:
            name, claimed = results.get(timeout=1)
        except queue.Empty:
            continue
        by_worker[name] = claimed
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    claims = [jid for claimed in by_worker.values() for jid, _ in claimed]
    assert len(by_worker) == N_PROCESSES
    assert sorted(claims) == sorted(ids)  # each job exactly once: no duplicate, none missed
    assert {attempt for claimed in by_worker.values() for _, attempt in claimed} == {1}
    assert sum(1 for claimed in by_worker.values() if claimed) >= 2  # they really competed
    finished = store.list_jobs(status=JobStatus.SUCCEEDED, limit=N_JOBS)
    assert len(finished) == N_JOBS
    for job in finished:
        assert job.result_path == f"/results/{job.id}"
        assert [w for w, claimed in by_worker.items() if job.id in dict(claimed)] == [job.worker_id]
