"""Resumable uploads against a real server: cut off mid-request, resumed by a new Client."""

import shutil
import uuid
from pathlib import Path

import httpx
import pytest
from _client_testkit import client_options, sha256_of

from icgd.client import Client, DatasetInvalid, ServerUnreachable
from icgd.client._upload import ResumeFile

CHUNK = 64 * 1024


class _Truncated(httpx.SyncByteStream):
    """A request body that sends its first ``keep`` bytes, then breaks the connection."""

    def __init__(self, body: bytes, keep: int):
        self.body = body
        self.keep = keep

    def __iter__(self):
        yield self.body[: self.keep]
        raise httpx.WriteError("the acquisition PC lost its network in the middle of a chunk")


class _CutOff(httpx.HTTPTransport):
    """A real HTTP transport whose ``cut_at``-th PATCH is broken off after ``keep`` bytes; from
    then on every request fails to connect, as if the client process had died."""

    def __init__(self, cut_at: int, keep: int):
        super().__init__()
        self.cut_at = cut_at
        self.keep = keep
        self.patches = 0
        self.dead = False

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        if self.dead:
            raise httpx.ConnectError("client gone", request=request)
        if request.method == "PATCH":
            self.patches += 1
            if self.patches == self.cut_at:
                request.stream = _Truncated(request.read(), self.keep)
                self.dead = True
        return super().handle_request(request)


class _Counting(httpx.HTTPTransport):
    """A real HTTP transport that counts PATCH requests and their body bytes, and can flip one
    byte of the ``corrupt_at``-th PATCH body (a bit error on the wire)."""

    def __init__(self, corrupt_at: int | None = None):
        super().__init__()
        self.patches = 0
        self.patched_bytes = 0
        self.corrupt_at = corrupt_at

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        if request.method == "PATCH":
            body = request.read()
            self.patches += 1
            self.patched_bytes += len(body)
            if self.patches == self.corrupt_at:
                flipped = bytearray(body)
                flipped[len(flipped) // 2] ^= 0xFF
                request.stream = httpx.ByteStream(bytes(flipped))
        return super().handle_request(request)


def _server_copy(server, name: str) -> Path:
    (found,) = list((server.storage / "datasets").glob(f"*/{name}"))
    return found


def _unique_copy(source: Path, tmp_path: Path, stem: str) -> Path:
    target = tmp_path / f"{stem}-{uuid.uuid4().hex[:8]}.h5"
    shutil.copyfile(source, target)
    return target


def test_upload_cut_off_mid_request_resumes_in_a_new_client(
    server, small_dataset, tmp_path, resume_file
):
    path = _unique_copy(small_dataset[0], tmp_path, "cut")
    size = path.stat().st_size
    assert size > 4 * CHUNK, "the dataset must span several chunks for this test"
    cut_at = 3  # two chunks are acknowledged, the third breaks off half-way
    options = client_options(resume_file, chunk_bytes=CHUNK)

    with Client(server.url, options=options, transport=_CutOff(cut_at, CHUNK // 2)) as first, \
            pytest.raises(ServerUnreachable):
        first.upload(path, progress=False)

    (entry,) = ResumeFile(resume_file).load().values()
    head = httpx.head(entry["upload_url"], headers={"Tus-Resumable": "1.0.0"})
    offset = int(head.headers["Upload-Offset"])
    assert offset == (cut_at - 1) * CHUNK  # acknowledged chunks only; the cut one is dropped

    counting = _Counting()
    with Client(server.url, options=options, transport=counting) as second:
        dataset = second.upload(path, progress=False)

    assert dataset.id == entry["dataset_id"]  # the same dataset, resumed
    assert dataset.status == "ready"
    assert counting.patched_bytes == size - offset  # nothing before the offset was resent
    assert sha256_of(_server_copy(server, path.name)) == sha256_of(path)
    assert ResumeFile(resume_file).load() == {}  # finished uploads are forgotten


def test_a_corrupted_chunk_is_rejected_by_checksum_and_resent(
    server, small_dataset, tmp_path, resume_file
):
    path = _unique_copy(small_dataset[0], tmp_path, "flip")
    chunks = -(-path.stat().st_size // CHUNK)
    counting = _Counting(corrupt_at=2)
    options = client_options(resume_file, chunk_bytes=CHUNK)
    with Client(server.url, options=options, transport=counting) as client:
        dataset = client.upload(path, progress=False)
    assert dataset.status == "ready"
    assert counting.patches == chunks + 1  # the corrupted chunk was sent twice
    assert sha256_of(_server_copy(server, path.name)) == sha256_of(path)


def test_uploading_the_same_unchanged_file_after_completion_makes_a_new_dataset(
    server, small_dataset, tmp_path, resume_file
):
    path = _unique_copy(small_dataset[0], tmp_path, "twice")
    with Client(server.url, options=client_options(resume_file)) as client:
        first = client.upload(path, progress=False, name="first", metadata={"sample": "MoS2"})
        second = client.upload(path, progress=False)
    assert first.id != second.id
    assert first.name == "first"
    assert first.metadata == {"sample": "MoS2"}
    assert second.name == path.stem
    assert first.info["scan_shape"] == [10, 10]


def test_a_dataset_the_probe_rejects_raises_with_the_reason(server, tmp_path, resume_file):
    import numpy as np

    path = tmp_path / "flat.npy"
    np.save(path, np.ones((5, 7), dtype=np.float32))
    with Client(server.url, options=client_options(resume_file)) as client, \
            pytest.raises(DatasetInvalid) as caught:
        client.upload(path, progress=False)
    assert caught.value.reason
    assert caught.value.document["status"] == "invalid"
    assert str(caught.value).startswith(f"dataset {caught.value.dataset_id} is invalid: ")
