"""kill -9 of the server in the middle of an upload: a new client, against the restarted
server, resumes the upload to the same dataset and the same sha256.

(An upload cut off by the *client* is tests/client/test_upload.py's; here the server dies.)
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from _serve import ServeProcess, free_port, icgd_command

_CLIENT_TESTS = str(Path(__file__).resolve().parents[1] / "client")
if _CLIENT_TESTS not in sys.path:
    sys.path.insert(0, _CLIENT_TESTS)

from _client_testkit import sha256_of  # noqa: E402

from icgd.client import (  # noqa: E402
    Client,
    ClientOptions,
    RetryPolicy,
    ServerUnreachable,
    UploadOptions,
)
from icgd.client._upload import ResumeFile  # noqa: E402

pytestmark = pytest.mark.slow

CHUNK = 64 * 1024
CUT_AT = 3  # two chunks are acknowledged; the server dies half-way through the third
HANG_GUARD_S = 120.0


def _serve_on(storage: Path, port: int, run: int) -> ServeProcess:
    """`icgd serve` on `port` (the client's resume file is keyed by the server's URL, so the
    restarted server must come back where it was), once `/readyz` answers."""
    out = storage.parent / f"serve-{run}.stdout"
    err = storage.parent / f"serve-{run}.stderr"
    argv = icgd_command("serve", "--storage", str(storage), "--port", str(port))
    argv += ["--workers", "1", "--log-level", "warning"]
    with out.open("wb") as o, err.open("wb") as e:
        proc = subprocess.Popen(argv, stdout=o, stderr=e, stdin=subprocess.DEVNULL)
    server = ServeProcess(f"http://127.0.0.1:{port}", storage, proc, out, err)
    try:
        with httpx.Client(timeout=5.0) as http:
            for _ in range(int(HANG_GUARD_S / 0.1)):
                assert proc.poll() is None, server.output()
                with contextlib.suppress(httpx.TransportError):
                    if http.get(server.url + "/readyz").status_code == 200:
                        return server
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(0.1)  # a pause that ends early if the server exits
        raise AssertionError(f"icgd serve never got ready:\n{server.output()}")
    except BaseException:
        server.stop(timeout_s=5.0)
        raise


class _KillsTheServer(httpx.HTTPTransport):
    """A real transport whose `cut_at`-th PATCH body stops half-way while the server is
    killed with SIGKILL; the rest of the body then has nowhere to go."""

    def __init__(self, server: ServeProcess, cut_at: int) -> None:
        super().__init__()
        self.server, self.cut_at, self.patches = server, cut_at, 0

    def _body(self, body: bytes) -> Iterator[bytes]:
        yield body[: len(body) // 2]
        self.server.proc.kill()
        self.server.proc.wait()
        yield body[len(body) // 2 :]

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        if request.method == "PATCH":
            self.patches += 1
            if self.patches == self.cut_at:
                request.stream = _Stream(self._body(request.read()))
        return super().handle_request(request)


class _Stream(httpx.SyncByteStream):
    def __init__(self, chunks: Iterator[bytes]) -> None:
        self.chunks = chunks

    def __iter__(self) -> Iterator[bytes]:
        yield from self.chunks


def test_an_upload_cut_by_a_server_kill_resumes_to_the_same_sha256(fault_data, tmp_path):
    path = tmp_path / "killed-upload.h5"
    shutil.copyfile(fault_data.path, path)
    size = path.stat().st_size
    assert size > (CUT_AT + 1) * CHUNK, "the file must span several chunks"
    resume_file = tmp_path / "cache" / "uploads.json"
    options = ClientOptions(
        timeout_s=30.0,
        retry=RetryPolicy(attempts=3, base_s=0.05, max_s=0.2),
        upload=UploadOptions(chunk_bytes=CHUNK),
        resume_file=resume_file,
    )
    storage, port = tmp_path / "storage", free_port()

    first = _serve_on(storage, port, 1)
    try:
        killer = _KillsTheServer(first, CUT_AT)
        with (
            Client(first.url, options=options, transport=killer) as client,
            pytest.raises(ServerUnreachable),
        ):
            client.upload(path, progress=False)
        assert first.proc.returncode == -9  # it really was killed mid-upload
    finally:
        first.stop(timeout_s=5.0)
    (entry,) = ResumeFile(resume_file).load().values()

    with _serve_on(storage, port, 2) as second:
        head = httpx.head(entry["upload_url"], headers={"Tus-Resumable": "1.0.0"})
        assert head.status_code == 200, (head.status_code, second.output())
        offset = int(head.headers["Upload-Offset"])
        # What was acknowledged survived; of the chunk in flight, at most what arrived.
        assert (CUT_AT - 1) * CHUNK <= offset <= (CUT_AT - 1) * CHUNK + CHUNK // 2
        with Client(second.url, options=options) as client:
            dataset = client.upload(path, progress=False)
        assert dataset.id == entry["dataset_id"]  # the same dataset, resumed
        assert dataset.status == "ready", dataset
    (stored,) = list((storage / "datasets").glob(f"*/{path.name}"))
    assert sha256_of(stored) == sha256_of(path)
    assert ResumeFile(resume_file).load() == {}
