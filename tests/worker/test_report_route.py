"""The report of a job: written by the worker with the results, served to its owner only
(``GET /v1/jobs/{id}/report``, text/html), listed in the manifest and included in the zip."""

from __future__ import annotations

import html
import io
import sys
import time
import zipfile
from pathlib import Path

import pytest
import zarr
from _jobkit import add_ready_dataset, running_supervisor

_SERVICE_TESTS = str(Path(__file__).resolve().parents[1] / "service")
if _SERVICE_TESTS not in sys.path:
    sys.path.insert(0, _SERVICE_TESTS)

from _service_testkit import live_server, ready_dataset, run_as_worker, submit  # noqa: E402
from test_plots import make_result  # noqa: E402

from worker.report import analyse_precision, write_report  # noqa: E402
from worker.store import JobStatus, open_store  # noqa: E402

SECTIONS = ("summary", "calibration", "timings", "plots", "precision", "config")


def test_the_report_is_served_to_its_owner_only_and_is_in_the_zip(tmp_path):
    tokens = {"alice": "", "bob": ""}
    with (
        live_server(tmp_path / "storage", tokens=tokens) as server,
        server.client(tokens["alice"]) as alice,
        server.client(tokens["bob"]) as bob,
    ):
        job = submit(alice, ready_dataset(alice, tmp_path)["id"])
        run_as_worker(server.store, job["id"], server.storage)
        url = job["links"]["self"] + "/report"
        absent = alice.get(url)
        assert absent.status_code == 404
        assert "no report" in absent.json()["detail"]
        result = make_result()
        write_report(result, server.storage / "jobs" / job["id"] / "report.html",
                     attrs={"job_id": job["id"]}, precision=analyse_precision(result))

        r = alice.get(url)
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/html")
        assert "default-src 'none'" in r.headers["content-security-policy"]
        assert job["id"] in r.text
        for section in SECTIONS:
            assert f'<section id="{section}">' in r.text
        other = bob.get(url)
        assert other.status_code == 404  # another user's job does not exist for bob
        assert "<section" not in other.text
        assert bob.get(f"/v1/jobs/{job['id']}/results.zip").status_code == 404

        # the job page links it, and its /ui copy serves the same page to the page's user
        page = alice.get(f"/ui/jobs/{job['id']}")
        assert f'href="/ui/jobs/{job["id"]}/report"' in page.text
        assert alice.get(f"/ui/jobs/{job['id']}/report").text == r.text
        assert bob.get(f"/ui/jobs/{job['id']}/report").status_code == 404

        job = alice.get(job["links"]["self"]).json()
        manifest = alice.get(job["links"]["results"]).json()
        assert manifest["links"]["report"].endswith(f"/v1/jobs/{job['id']}/report")
        archive = zipfile.ZipFile(io.BytesIO(alice.get(manifest["links"]["zip"]).content))
        assert archive.read("report.html").decode() == r.text


def test_a_job_writes_its_report_plots_and_precision_summary(tiny_data, tmp_path):
    store = open_store(f"sqlite://{tmp_path / 'jobs.db'}")
    try:
        job = store.create_job("alice", add_ready_dataset(store, tiny_data.path),
                               tiny_data.config(12))
        with running_supervisor(f"sqlite://{store.path}", tmp_path / "storage"):
            deadline = time.monotonic() + 240
            while store.get_job(job.id).status in (JobStatus.QUEUED, JobStatus.RUNNING):
                assert time.monotonic() < deadline, "the job did not finish"
                time.sleep(0.05)
        done = store.get_job(job.id)
    finally:
        store.close()
    assert done.status is JobStatus.SUCCEEDED, done.error
    job_dir = tmp_path / "storage" / "jobs" / job.id
    text = (job_dir / "report.html").read_text(encoding="utf-8")
    for section in SECTIONS:
        assert f'<section id="{section}">' in text
    assert text.count("data:image/png;base64,") == 5
    for name in ("phase", "amplitude", "probe", "positions", "error"):
        for suffix in (".png", ".svg", ".thumb.png"):
            assert (job_dir / "previews" / f"{name}{suffix}").is_file()
    precision = zarr.open_group(done.result_path, mode="r").attrs["precision"]
    assert precision["status"] in ("measured", "declined")
    if precision["status"] == "declined":
        assert precision["reason"]
        assert html.escape(precision["reason"]) in text
    else:
        pytest.fail("the tiny simulated dataset is not a crystal: expected a refusal")
