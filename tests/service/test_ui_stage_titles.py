"""The job pages show each stage's title from the job's progress record (the worker wrote the
workflow's title for the job's mode there); they keep no table of their own."""

from __future__ import annotations

from pathlib import Path

from service.ui._job_pages import _current_title, _stage_rows
from worker.progress import ProgressTracker, StageSpec
from worker.store import JobStore, open_store

FILES = [{"name": "scan.npy", "size": 1024, "sha256": "0" * 64}]


def _running_job(store: JobStore, tracker: ProgressTracker):
    dataset = store.create_dataset("alice", "scan", FILES)
    job = store.create_job("alice", dataset.id, {"mode": "gd"})
    store.claim("w1", 30)
    store.heartbeat(job.id, "w1", 30, tracker.record())
    return store.get_job(job.id)


def test_the_stage_rows_and_heading_show_the_records_titles(tmp_path: Path) -> None:
    tracker = ProgressTracker(
        [StageSpec("stage1", "stage 1: first <title>", 2), StageSpec("stage2", "made up", 3)],
        5,
        clock=lambda: 1_700_000_000.0,
    )
    with open_store(f"sqlite://{tmp_path / 'jobs.db'}") as store:
        fresh = _running_job(store, tracker)
        assert _current_title(fresh.progress_record) == "—"  # no stage reported yet
        tracker.report("stage1", 2, 1, 0.5, 0.0)
        tracker.report("stage2", 1, 2, 0.25, 0.125)
        job = _running_job(store, tracker)
    rows = _stage_rows(job)
    assert "Stage 1: first &lt;title&gt;" in rows  # capitalised, HTML-escaped
    assert "Made up" in rows
    assert "0.25" in rows
    assert _current_title(job.progress_record) == "Made up"
