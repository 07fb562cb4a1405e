"""The client on a server with API tokens: bearer auth everywhere, zarr over HTTP included."""

import subprocess
import time

import httpx
import numpy as np
import pytest
from _client_testkit import client_options, job_config
from _serve import icgd_command, start_serve

from icgd.client import Client, NotFound, Unauthorized


def _token_cli(storage, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        icgd_command("token", *args, "--storage", str(storage)),
        capture_output=True,
        text=True,
        check=True,
    )


def _token(storage, user: str, *args: str) -> str:
    return _token_cli(storage, "create", "--user", user, *args).stdout.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def token_server(tmp_path_factory):
    storage = tmp_path_factory.mktemp("auth") / "storage"
    storage.mkdir()
    tokens = {user: _token(storage, user) for user in ("alice", "bob")}
    with start_serve(storage) as server:
        yield server, tokens


def test_owner_reads_results_over_http_with_the_token_others_get_404(
    token_server, small_dataset, tmp_path
):
    server, tokens = token_server
    path, sim = small_dataset
    options = client_options(tmp_path / "uploads.json")
    schedule = {"A": 1, "B": 2, "C": 3, "final": 1}
    with Client(server.url, tokens["alice"], options=options) as alice:
        dataset = alice.upload(path, progress=False)
        job = alice.submit(dataset, job_config(sim, mode="none", schedule=schedule))
        job.wait(progress=False, timeout=120)
        final = job.results()["positions/final"][:]  # fsspec sends the bearer header
        calibrated = job.results()["positions/calibrated"][:]
        archive = job.download(tmp_path / "alice.zip")
    np.testing.assert_array_equal(final, calibrated)  # mode "none": positions stay put
    assert archive.stat().st_size > 0

    with Client(server.url, tokens["bob"], options=options) as bob:
        with pytest.raises(NotFound):
            bob.job(job.id).status()
        with pytest.raises(NotFound):
            bob.dataset(dataset.id)
        assert job.id not in [j.id for j in bob.jobs()]

    with Client(server.url, options=options) as anonymous, pytest.raises(Unauthorized) as caught:
        anonymous.jobs()
    assert "token" in caught.value.detail


def test_job_pages_ask_for_a_token_in_plain_html(token_server):
    server, _ = token_server
    response = httpx.get(f"{server.url}/ui/jobs")
    assert response.status_code == 401
    assert response.headers["content-type"].startswith("text/html")
    assert "Sign-in needed" in response.text
    assert "Bearer" in response.text


def test_revoked_and_expired_tokens_are_refused_with_the_reason(token_server, tmp_path):
    server, _ = token_server
    short = _token(server.storage, "carol", "--expires-in", "0.00001")  # 0.864 s
    kept = _token(server.storage, "dave")
    options = client_options(tmp_path / "uploads.json")
    with Client(server.url, kept, options=options) as dave:
        assert list(dave.jobs()) == []
        listed = _token_cli(server.storage, "list", "--user", "dave").stdout.splitlines()
        token_id = listed[1].split()[0]
        _token_cli(server.storage, "revoke", token_id)
        with pytest.raises(Unauthorized) as caught:  # the very next request
            dave.jobs()
    assert f"token {token_id} was revoked" in caught.value.detail
    time.sleep(1.0)
    with Client(server.url, short, options=options) as carol, pytest.raises(Unauthorized) as caught:
        carol.jobs()
    assert "expired on" in caught.value.detail
    assert "icgd token create" in caught.value.detail
    listed = _token_cli(server.storage, "list").stdout
    assert {line.split()[1]: line.split()[5] for line in listed.splitlines()[1:]} == {
        "alice": "live",
        "bob": "live",
        "carol": "expired",
        "dave": "revoked",
    }
