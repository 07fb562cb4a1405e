"""Jobs through the client against a real server + worker: waiting, results, errors."""

import time
import zipfile

import httpx
import numpy as np
import pytest
import zarr
from _client_testkit import client_options, job_config

from icgd.client import (
    STAGE_ORDER,
    Client,
    JobFailed,
    NotFound,
    RetryPolicy,
    ServerUnreachable,
    Unauthorized,
    ValidationFailed,
)
from icgd.client._client import ClientOptions

SCHEDULE = {"A": 2, "B": 6, "C": 8, "final": 2}


@pytest.fixture(scope="module")
def dataset(server, small_dataset, tmp_path_factory):
    """The small dataset, uploaded once for this module."""
    resume = tmp_path_factory.mktemp("resume") / "uploads.json"
    with Client(server.url, options=client_options(resume)) as client:
        return client.upload(small_dataset[0], progress=False)


@pytest.fixture(scope="module")
def finished(server, small_dataset, dataset, tmp_path_factory):
    """One iCGD job run to the end: (job id, every status document ``wait`` reported)."""
    resume = tmp_path_factory.mktemp("resume") / "uploads.json"
    seen: list[dict] = []
    with Client(server.url, options=client_options(resume)) as client:
        job = client.submit(dataset, job_config(small_dataset[1], schedule=SCHEDULE))
        final = job.wait(progress=True, timeout=120, on_update=seen.append)
    assert final["status"] == "succeeded", final
    return job.id, seen


def test_wait_reports_the_stages_in_order(finished, capsys):
    _, seen = finished
    final = seen[-1]
    expected_totals = {
        "stage1": SCHEDULE["A"],
        "stage2": SCHEDULE["B"] - SCHEDULE["A"],
        "stage3": SCHEDULE["C"] - SCHEDULE["B"],
        "stage4": SCHEDULE["final"],
    }
    names = [s["name"] for s in final["stages"]]
    assert names == [n for n in STAGE_ORDER if n in names]
    assert set(expected_totals) <= set(names)
    for stage in final["stages"]:
        assert stage["status"] == "done", stage
        assert stage["iteration"] == stage["iterations_total"]
        if stage["name"] in expected_totals:
            assert stage["iterations_total"] == expected_totals[stage["name"]]
    assert final["progress"] == pytest.approx(1.0)
    observed = [STAGE_ORDER.index(d["stage"]) for d in seen if d.get("stage")]
    assert observed == sorted(observed), "a stage was reported after a later one"
    progress = [d["progress"] for d in seen]
    assert progress == sorted(progress)


def test_results_open_as_zarr_over_http_and_equal_the_files_on_the_server(
    server, client, finished
):
    job_id, _ = finished
    remote = client.job(job_id).results()
    local = zarr.open_group(str(server.storage / "jobs" / job_id / "results.zarr"), mode="r")
    for key in ("object", "probe", "positions/nominal", "positions/final", "metrics/error"):
        np.testing.assert_array_equal(remote[key][:], local[key][:])
    assert remote["object"].dtype == np.complex64
    assert remote["positions/final"].shape == (100, 2)
    assert dict(remote.attrs) == dict(local.attrs)
    with pytest.raises(Exception, match="read"):
        remote["positions/final"][0, 0] = 1.0


def test_download_writes_the_zip_atomically(server, client, finished, tmp_path):
    job_id, _ = finished
    path = client.job(job_id).download(tmp_path)
    assert path == tmp_path / f"{job_id}.zip"
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left behind
    assert zipfile.is_zipfile(path)
    store = zarr.storage.ZipStore(path, mode="r")
    try:
        names = zipfile.ZipFile(path).namelist()
        assert "results.zarr/zarr.json" in names
        assert "previews/phase.png" in names
        group = zarr.open_group(store, mode="r", path="results.zarr")
        local = zarr.open_group(str(server.storage / "jobs" / job_id / "results.zarr"), mode="r")
        np.testing.assert_array_equal(group["positions/final"][:], local["positions/final"][:])
    finally:
        store.close()


def test_jobs_lists_the_finished_job_and_filters_by_status(client, finished):
    job_id, _ = finished
    assert job_id in [j.id for j in client.jobs(status="succeeded")]
    assert job_id not in [j.id for j in client.jobs(status="failed")]


def test_cancel_stops_a_running_job_and_wait_raises_job_failed(client, small_dataset, dataset):
    long = {"A": 2, "B": 5000, "C": 5000, "final": 0}
    job = client.submit(dataset, job_config(small_dataset[1], mode="gd", schedule=long))
    deadline = time.monotonic() + 60
    while job.status()["status"] != "running":
        assert time.monotonic() < deadline, "the job never started"
        time.sleep(0.1)
    assert job.cancel()["cancel_requested"] is True
    with pytest.raises(JobFailed) as caught:
        job.wait(progress=False, timeout=60)
    assert caught.value.job_status == "cancelled"
    assert job.wait(progress=False, raise_on_failure=False)["status"] == "cancelled"


def test_a_config_the_server_rejects_surfaces_field_and_fix(client, small_dataset, dataset):
    config = job_config(small_dataset[1])
    config["schedule"] = {"A": 10, "B": 5, "C": 20, "final": 1}
    with pytest.raises(ValidationFailed) as caught:
        client.submit(dataset, config)
    exc = caught.value
    assert exc.status == 422
    assert "schedule.B" in exc.detail
    assert any("schedule" in [str(p) for p in e["loc"]] for e in exc.problem["errors"])
    assert "schedule.B" in str(exc)


def test_unknown_job_and_bad_token_raise_typed_errors_with_detail(server, client):
    with pytest.raises(NotFound) as caught:
        client.job("no-such-job").status()
    assert "no-such-job" in caught.value.detail
    with Client(server.url, token="not-a-token") as stranger, pytest.raises(Unauthorized) as bad:
        stranger.jobs()
    assert bad.value.status == 401
    assert "token" in bad.value.detail


def test_an_unreachable_server_raises_server_unreachable():
    with socket_port() as port:
        options = ClientOptions(retry=RetryPolicy(attempts=2, base_s=0.01))
        with Client(f"http://127.0.0.1:{port}", options=options) as nobody, \
                pytest.raises(ServerUnreachable, match="cannot reach"):
            nobody.jobs()


class socket_port:
    """A loopback port that is bound but not listening (connections are refused)."""

    def __enter__(self) -> int:
        import socket

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.bind(("127.0.0.1", 0))
        return int(self.sock.getsockname()[1])

    def __exit__(self, *exc: object) -> None:
        self.sock.close()


class _NoEvents(httpx.HTTPTransport):
    """A real transport behind a proxy that breaks every event stream."""

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/events"):
            raise httpx.ReadError("the proxy dropped the event stream", request=request)
        return super().handle_request(request)


def test_wait_falls_back_to_polling_when_the_event_stream_fails(
    server, small_dataset, dataset, resume_file
):
    seen: list[dict] = []
    with Client(server.url, options=client_options(resume_file), transport=_NoEvents()) as c:
        job = c.submit(dataset, job_config(small_dataset[1], mode="none", schedule=SCHEDULE))
        final = job.wait(progress=False, timeout=120, on_update=seen.append)
    assert final["status"] == "succeeded"
    assert [s["status"] for s in final["stages"]] == ["done"] * len(final["stages"])
    observed = [STAGE_ORDER.index(d["stage"]) for d in seen if d.get("stage")]
    assert observed == sorted(observed)


def test_report_is_the_workers_html_page_and_saves_atomically(server, client, finished, tmp_path):
    job_id, _ = finished
    job = client.job(job_id)
    page = job.report()
    assert page.startswith("<!DOCTYPE html>")
    assert f"job {job_id}" in page
    assert page == (server.storage / "jobs" / job_id / "report.html").read_text(encoding="utf-8")
    path = job.save_report(tmp_path)
    assert path == tmp_path / f"{job_id}.report.html"
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left behind
    assert path.read_text(encoding="utf-8") == page
    assert job.save_report(tmp_path / "sub" / "r.html").read_text(encoding="utf-8") == page
    with pytest.raises(NotFound) as caught:
        client.job("no-such-job").report()
    assert "no-such-job" in caught.value.detail
