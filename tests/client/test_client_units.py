"""The client's server-free parts: SSE parsing, retry delays, resume file, config loading,
error messages."""

import json
import os

import pytest

from icgd.client import ApiError, JobFailed, RetryPolicy, ValidationFailed, load_config
from icgd.client._http import resolve_token, resolve_url
from icgd.client._jobs import _parse_sse
from icgd.client._upload import LocalFile, ResumeFile, UploadFailed, _local_files


def test_sse_parser_dispatches_events_with_names_ids_and_multiline_data():
    stream = [
        ": keep-alive",
        "",
        "id: 1",
        "event: progress",
        'data: {"status":',
        'data: "running"}',
        "",
        "event: end",
        "data:{\"status\": \"succeeded\"}",
        "",
        "data: trailing without blank line",
    ]
    events = list(_parse_sse(iter(stream)))
    assert events == [
        ("progress", '{"status":\n"running"}', "1"),
        ("end", '{"status": "succeeded"}', "1"),
        ("message", "trailing without blank line", "1"),
    ]


def test_retry_delays_grow_exponentially_and_are_capped():
    policy = RetryPolicy(attempts=6, base_s=0.5, max_s=3.0)
    assert [policy.delay_s(k) for k in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]


def test_url_and_token_come_from_argument_then_environment(monkeypatch):
    monkeypatch.setenv("ICGD_URL", "http://10.0.0.5:9000/")
    monkeypatch.setenv("ICGD_TOKEN", "from-env")
    assert resolve_url(None) == "http://10.0.0.5:9000"
    assert resolve_url("http://127.0.0.1:1234/") == "http://127.0.0.1:1234"
    assert resolve_token(None) == "from-env"
    assert resolve_token("given") == "given"
    with pytest.raises(ValueError, match="http://"):
        resolve_url("127.0.0.1:8000")


def test_resume_file_updates_atomically_and_survives_corruption(tmp_path):
    path = tmp_path / "sub" / "uploads.json"
    resume = ResumeFile(path)
    assert resume.load() == {}
    resume.update({"a": {"dataset_id": "d1", "upload_url": "u1"}})
    resume.update({"b": {"dataset_id": "d1", "upload_url": "u2"}})
    assert resume.get("a")["upload_url"] == "u1"
    resume.update({}, drop=["a"])
    assert set(resume.load()) == {"b"}
    assert [p.name for p in path.parent.iterdir() if p.name.startswith(".uploads-")] == []
    path.write_text("{not json")
    assert resume.load() == {}
    resume.update({"c": {"dataset_id": "d2", "upload_url": "u3"}})
    assert set(json.loads(path.read_text())["entries"]) == {"c"}


def test_resume_key_changes_when_the_file_changes(tmp_path):
    path = tmp_path / "scan.h5"
    path.write_bytes(b"0123456789")
    (first,) = _local_files([path], progress=False)
    assert first.size == 10
    assert first.name == "scan.h5"
    path.write_bytes(b"0123456789abc")
    os.utime(path, ns=(first.mtime_ns + 10**9, first.mtime_ns + 10**9))
    (second,) = _local_files([path], progress=False)
    assert first.resume_key("http://s") != second.resume_key("http://s")
    assert isinstance(first, LocalFile)
    with pytest.raises(UploadFailed, match="changed while it was being uploaded"):
        first.check_unchanged()


def test_local_files_reject_directories_missing_files_and_duplicate_names(tmp_path):
    with pytest.raises(UploadFailed, match="is a directory"):
        _local_files([tmp_path], progress=False)
    with pytest.raises(UploadFailed, match="no such file"):
        _local_files([tmp_path / "absent.h5"], progress=False)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "x.h5").write_bytes(b"1")
    (tmp_path / "b" / "x.h5").write_bytes(b"2")
    with pytest.raises(UploadFailed, match=r"share the name 'x\.h5'"):
        _local_files([tmp_path / "a" / "x.h5", tmp_path / "b" / "x.h5"], progress=False)


def test_load_config_reads_json_and_toml_and_names_the_bad_byte(tmp_path):
    good = tmp_path / "c.json"
    good.write_text('{"mode": "gd", "schedule": {"A": 1}}')
    assert load_config(good) == {"mode": "gd", "schedule": {"A": 1}}
    toml = tmp_path / "c.toml"
    toml.write_text('mode = "icgd"\n[schedule]\nA = 3\n')
    assert load_config(toml) == {"mode": "icgd", "schedule": {"A": 3}}
    bad = tmp_path / "bad.json"
    first_line, second_line = '{"mode": "gd",\n', ' "schedule": }'
    bad.write_text(first_line + second_line)
    at = len(first_line) + second_line.index("}")  # where a value was expected
    column = second_line.index("}") + 1
    with pytest.raises(ValueError, match=rf"line 2 column {column} \(byte {at}\)"):
        load_config(bad)
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    with pytest.raises(ValueError, match="JSON object"):
        load_config(listed)
    with pytest.raises(ValueError, match="cannot read"):
        load_config(tmp_path / "absent.json")
    original = {"mode": "gd"}
    copy = load_config(original)
    copy["mode"] = "none"
    assert original == {"mode": "gd"}


def test_api_error_message_carries_title_detail_and_field_errors():
    problem = {
        "type": "urn:icgd:problem:validation-error",
        "title": "Unprocessable Content",
        "status": 422,
        "detail": "config.schedule: B must be ≥ A",
        "errors": [{"loc": ["body", "config", "schedule"], "msg": "B must be ≥ A", "type": "v"}],
    }
    exc = ValidationFailed(422, problem, method="POST", url="http://s/v1/jobs")
    text = str(exc)
    assert "422 Unprocessable Content: config.schedule: B must be ≥ A" in text
    assert "body.config.schedule: B must be ≥ A" in text
    assert exc.problem == problem
    assert exc.problem is not problem
    assert isinstance(exc, ApiError)
    assert exc.status == 422


def test_job_failed_names_kind_and_detail():
    exc = JobFailed("j1", {"status": "failed", "error": {"kind": "user_error", "detail": "NaN"}})
    assert str(exc) == "job j1 failed (user_error): NaN"
    assert (exc.kind, exc.detail, exc.job_status) == ("user_error", "NaN", "failed")
