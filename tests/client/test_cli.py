"""The client commands of the CLI against a real server: output, --json, exit codes."""

import json
import zipfile

import pytest
from _client_testkit import job_config

from icgd.cli import EXIT_FAILED, EXIT_OK, EXIT_SERVER, EXIT_USAGE, main

SCHEDULE = {"A": 1, "B": 3, "C": 4, "final": 1}


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ICGD_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("ICGD_TOKEN", raising=False)


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def config_file(tmp_path, small_dataset):
    path = tmp_path / "config.json"
    path.write_text(json.dumps(job_config(small_dataset[1], mode="none", schedule=SCHEDULE)))
    return path


def test_upload_submit_watch_status_download(server, small_dataset, config_file, tmp_path, capsys):
    url = ("--url", server.url)
    code, out, _ = _run(capsys, "upload", str(small_dataset[0]), "--name", "cli", "--json", *url)
    assert code == EXIT_OK
    uploaded = json.loads(out)
    assert uploaded["status"] == "ready"
    assert uploaded["name"] == "cli"

    code, out, _ = _run(
        capsys, "submit", "--dataset", uploaded["id"], "--config", str(config_file),
        "--label", "run=cli", "-q", *url,
    )
    assert code == EXIT_OK
    job_id = out.strip()

    code, out, _ = _run(capsys, "watch", job_id, "--json", *url)
    assert code == EXIT_OK
    lines = [json.loads(line) for line in out.splitlines()]
    assert lines[-1]["status"] == "succeeded"
    assert all(line["id"] == job_id for line in lines)

    code, out, _ = _run(capsys, "status", job_id, *url)
    assert code == EXIT_OK
    assert f"job {job_id}  succeeded  100.0 %" in out
    assert "stage4" in out

    code, out, _ = _run(capsys, "status", "--json", "--status", "succeeded", *url)
    assert code == EXIT_OK
    listed = {d["id"]: d for d in json.loads(out)}
    assert listed[job_id]["labels"] == {"run": "cli"}

    dest = tmp_path / "out.zip"
    code, out, _ = _run(capsys, "download", job_id, str(dest), *url)
    assert code == EXIT_OK
    assert out.strip() == str(dest)
    assert zipfile.is_zipfile(dest)


def test_submit_uploads_and_waits(server, small_dataset, config_file, capsys):
    code, out, _ = _run(
        capsys, "submit", str(small_dataset[0]), "--config", str(config_file), "--wait",
        "--json", "--url", server.url,
    )
    assert code == EXIT_OK
    assert json.loads(out)["status"] == "succeeded"


def test_a_rejected_config_exits_2_naming_the_field(server, small_dataset, tmp_path, capsys):
    config = job_config(small_dataset[1], schedule={"A": 4, "B": 2, "C": 5, "final": 0})
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(config))
    code, _, err = _run(
        capsys, "submit", str(small_dataset[0]), "--config", str(path), "-q", "--url", server.url
    )
    assert code == EXIT_USAGE
    assert "schedule.B" in err


def test_a_config_that_is_not_json_exits_2_before_uploading(
    server, small_dataset, tmp_path, capsys
):
    path = tmp_path / "broken.json"
    path.write_text("{")
    code, _, err = _run(
        capsys, "submit", str(small_dataset[0]), "--config", str(path), "--url", server.url
    )
    assert code == EXIT_USAGE
    assert "not valid JSON" in err
    assert "hashing" not in err  # nothing was uploaded


def test_missing_file_and_unknown_job_exit_codes(server, tmp_path, capsys):
    code, _, err = _run(capsys, "upload", str(tmp_path / "absent.h5"), "--url", server.url)
    assert code == EXIT_USAGE
    assert "absent.h5: not found" in err
    code, _, err = _run(capsys, "status", "nope", "--url", server.url)
    assert code == EXIT_SERVER
    assert "404" in err
    assert "'nope'" in err


def test_cancel_of_a_queued_job_and_watch_exits_1(server, small_dataset, tmp_path, capsys):
    config = job_config(small_dataset[1], mode="gd", schedule={"A": 1, "B": 4000, "C": 4000,
                                                                "final": 0})
    path = tmp_path / "long.json"
    path.write_text(json.dumps(config))
    code, out, _ = _run(
        capsys, "submit", str(small_dataset[0]), "--config", str(path), "-q", "--url", server.url
    )
    assert code == EXIT_OK
    job_id = out.strip()
    code, out, _ = _run(capsys, "cancel", job_id, "--json", "--url", server.url)
    assert code == EXIT_OK
    assert json.loads(out)["cancel_requested"] is True
    code, _, err = _run(capsys, "watch", job_id, "-q", "--timeout", "60", "--url", server.url)
    assert code == EXIT_FAILED
    assert f"job {job_id} cancelled" in err


def test_download_report_and_analyze_a_jobs_results(server, small_dataset, config_file, tmp_path,
                                                    capsys):
    url = ("--url", server.url)
    code, out, _ = _run(capsys, "submit", str(small_dataset[0]), "--config", str(config_file),
                        "--wait", "-q", "--json", *url)
    assert code == EXIT_OK
    job_id = json.loads(out)["id"]
    on_server = server.storage / "jobs" / job_id

    folder = tmp_path / "reports"
    folder.mkdir()
    code, out, _ = _run(capsys, "download", job_id, str(folder), "--report", *url)
    assert code == EXIT_OK
    assert out.strip() == str(folder / f"{job_id}.report.html")
    assert [p.name for p in folder.iterdir()] == [f"{job_id}.report.html"]  # no zip
    page = (folder / f"{job_id}.report.html").read_text(encoding="utf-8")
    assert page == (on_server / "report.html").read_text(encoding="utf-8")
    code, out, _ = _run(capsys, "download", job_id, str(tmp_path / "r.html"), "--report",
                        "--json", *url)
    assert code == EXIT_OK
    assert json.loads(out)["kind"] == "report"
    assert (tmp_path / "r.html").read_text(encoding="utf-8") == page

    zip_path = tmp_path / "results.zip"
    assert _run(capsys, "download", job_id, str(zip_path), *url)[0] == EXIT_OK
    assert zipfile.ZipFile(zip_path).read("report.html").decode("utf-8") == page

    # the 10 × 10 scan of 0.4 Å steps is too small to analyse: the worker declined, with why
    documents = []
    for source in (f"{server.url}/v1/jobs/{job_id}/results/zarr", str(zip_path),
                   str(on_server / "results.zarr")):
        code, out, err = _run(capsys, "analyze", source, "--json")
        assert code == EXIT_OK, err
        documents.append(json.loads(out))
    for document in documents:
        assert document["status"] == "declined"
        assert "smaller than" in document["reason"]
        assert {k: v for k, v in document.items() if k != "source"} == {
            k: v for k, v in documents[0].items() if k != "source"
        }
    code, out, _ = _run(capsys, "analyze", f"{server.url}/v1/jobs/{job_id}/results/zarr")
    assert code == EXIT_OK
    assert ": declined" in out.splitlines()[0]
    assert "smaller than" in out

    code, _, err = _run(capsys, "analyze", f"{server.url}/v1/jobs/nope/results/zarr")
    assert code == EXIT_SERVER
    assert "404" in err
