"""Resumable dataset uploads: a tus 1.0 client (core + checksum) with a resume file.

Flow: hash each local file (sha256), create the dataset (``POST /v1/datasets``, one tus upload
URL per file), then send each file in chunks with ``PATCH`` + ``Upload-Offset`` +
``Upload-Checksum: sha256 <base64>``. After a dropped connection or a 5xx the client backs off,
asks the server how much it really has (``HEAD`` → ``Upload-Offset``) and continues from there.

The upload URLs are kept in a small JSON resume file keyed by server, file path, size,
modification time and sha256, so a later process (a new :class:`~icgd.client.Client`) that
uploads the same unchanged files resumes the same dataset instead of starting again.
"""

import base64
import contextlib
import hashlib
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from icgd.client._http import Transport
from icgd.client.errors import (
    ApiError,
    Conflict,
    DatasetInvalid,
    IcgdError,
    NotFound,
    ServerUnreachable,
    UploadFailed,
)

__all__ = [
    "LocalFile",
    "ResumeFile",
    "UploadOptions",
    "default_resume_file",
    "upload_files",
    "wait_ready",
]

TUS_VERSION = "1.0.0"
_TUS = {"Tus-Resumable": TUS_VERSION}
_CHECKSUM_MISMATCH = 460
_RESUME_MAX_AGE_S = 30 * 24 * 3600.0
_HASH_BLOCK = 4 << 20


@dataclass(frozen=True)
class UploadOptions:
    """Knobs of one upload."""

    chunk_bytes: int = 8 << 20
    """Bytes per PATCH request (each carries its own sha256 checksum)."""
    ready_timeout_s: float = 3600.0
    """How long to wait for the dataset to be ready (the server's sha256 check and format
    probe, then a worker's scan of every value), seconds."""
    poll_interval_s: float = 0.5
    """Longest pause between dataset status polls, seconds."""

    def __post_init__(self) -> None:
        if self.chunk_bytes < 1:
            raise ValueError(f"chunk_bytes must be ≥ 1 (got {self.chunk_bytes})")


@dataclass(frozen=True)
class LocalFile:
    """One local file to upload, identified by path, size, modification time and content."""

    path: Path
    name: str
    size: int
    mtime_ns: int
    sha256: str

    def resume_key(self, server: str) -> str:
        """Key of this file's entry in the resume file."""
        return f"{server}|{self.path}|{self.size}|{self.mtime_ns}|{self.sha256}"

    def check_unchanged(self) -> None:
        """Raise :class:`UploadFailed` when the file changed since it was hashed."""
        st = self.path.stat()
        if st.st_size != self.size or st.st_mtime_ns != self.mtime_ns:
            raise UploadFailed(
                f"{self.path} changed while it was being uploaded (size {self.size} → "
                f"{st.st_size}); wait until the acquisition has finished writing it and retry"
            )


def default_resume_file() -> Path:
    """``$ICGD_CACHE_DIR/uploads.json``, else ``$XDG_CACHE_HOME/icgd/uploads.json``, else
    ``~/.cache/icgd/uploads.json``."""
    if os.environ.get("ICGD_CACHE_DIR"):
        base = Path(os.environ["ICGD_CACHE_DIR"])
    elif os.environ.get("XDG_CACHE_HOME"):
        base = Path(os.environ["XDG_CACHE_HOME"]) / "icgd"
    else:
        base = Path.home() / ".cache" / "icgd"
    return base / "uploads.json"


class ResumeFile:
    """The JSON file that maps a local file (see :meth:`LocalFile.resume_key`) to the dataset
    and tus upload URL it is being sent to. Writes are atomic (temporary file + rename) and,
    where the platform has ``fcntl``, serialised by a lock file."""

    def __init__(self, path: Path):
        self.path = path

    def load(self) -> dict[str, dict[str, Any]]:
        """All entries; an unreadable file counts as empty (it is only a cache)."""
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}
        entries = data.get("entries") if isinstance(data, dict) else None
        return {k: v for k, v in (entries or {}).items() if isinstance(v, dict)}

    def get(self, key: str) -> dict[str, Any] | None:
        """The entry for ``key``, or None."""
        return self.load().get(key)

    def update(self, put: dict[str, dict[str, Any]], drop: Sequence[str] = ()) -> None:
        """Add or replace the ``put`` entries and remove the ``drop`` keys, atomically."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self._locked():
            entries = self.load()
            now = time.time()
            entries = {
                k: v
                for k, v in entries.items()
                if now - float(v.get("saved", now)) < _RESUME_MAX_AGE_S and k not in drop
            }
            entries.update({k: {**v, "saved": now} for k, v in put.items()})
            fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".uploads-", suffix=".json")
            try:
                with os.fdopen(fd, "w", encoding="utf-8") as fh:
                    json.dump({"version": 1, "entries": entries}, fh, indent=1)
                os.replace(tmp, self.path)
            except BaseException:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
                raise

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows: atomic replace only
            yield
            return
        with open(self.path.with_suffix(".lock"), "a+b") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)


def _local_files(paths: Sequence[str | os.PathLike], progress: bool) -> list[LocalFile]:
    resolved = []
    for raw in paths:
        path = Path(raw).expanduser().resolve()
        if path.is_dir():
            raise UploadFailed(
                f"{path} is a directory; upload a single file (for a zarr store: zip it, "
                "e.g. with zarr's ZipStore, or register it server-side)"
            )
        if not path.is_file():
            raise UploadFailed(f"{path}: no such file")
        resolved.append(path)
    if not resolved:
        raise UploadFailed("no files to upload: give at least one path")
    names = [p.name for p in resolved]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise UploadFailed(
            f"two files share the name {duplicates[0]!r}; a dataset's file names must be unique"
        )
    total = sum(p.stat().st_size for p in resolved)
    files = []
    with _bar(total, "hashing", progress) as bar:
        for path in resolved:
            st = path.stat()
            digest = hashlib.sha256()
            with path.open("rb") as fh:
                while block := fh.read(_HASH_BLOCK):
                    digest.update(block)
                    bar.update(len(block))
            files.append(LocalFile(path, path.name, st.st_size, st.st_mtime_ns, digest.hexdigest()))
    for f in files:
        f.check_unchanged()
    return files


def _bar(total: int, desc: str, enabled: bool, initial: int = 0) -> tqdm:
    return tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit="B",
        unit_scale=True,
        unit_divisor=1024,
        file=sys.stderr,
        disable=not enabled,
        leave=enabled,
        dynamic_ncols=True,
    )


def _upload_urls(document: dict[str, Any], files: Sequence[LocalFile]) -> dict[str, str]:
    """The tus URL of each file from the dataset-creation answer (``uploads`` list or the
    ``files`` entries' ``upload_url``)."""
    urls: dict[str, str] = {}
    for item in list(document.get("uploads") or []) + list(document.get("files") or []):
        if not isinstance(item, dict):
            continue
        url = item.get("upload_url") or item.get("url") or item.get("location")
        name = item.get("name") or item.get("file_name")
        if url and name and name not in urls:
            urls[str(name)] = str(url)
    missing = [f.name for f in files if f.name not in urls]
    if missing:
        raise UploadFailed(
            f"the server's answer to POST /v1/datasets has no upload URL for {missing}; "
            "is the server an icgd server of a compatible version?"
        )
    return urls


def _head_offset(transport: Transport, url: str, length: int) -> int:
    response = transport.request("HEAD", url, headers={**_TUS, "Cache-Control": "no-store"})
    try:
        offset = int(response.headers["Upload-Offset"])
    except (KeyError, ValueError) as exc:
        raise UploadFailed(f"HEAD {url} gave no valid Upload-Offset header") from exc
    server_length = response.headers.get("Upload-Length")
    if server_length is not None and int(server_length) != length:
        raise Conflict(
            409,
            {"title": "length mismatch", "detail": f"server expects {server_length} bytes, "
             f"the local file has {length}"},
            method="HEAD",
            url=url,
        )
    return offset


def _try_resume(
    transport: Transport, files: Sequence[LocalFile], resume: ResumeFile
) -> tuple[str, dict[str, str], dict[str, int]] | None:
    """The dataset id, upload URLs and server offsets of an earlier, unfinished upload of
    exactly these files, or None when there is nothing (valid) to resume."""
    entries = [resume.get(f.resume_key(transport.url)) for f in files]
    if any(e is None for e in entries):
        return None
    dataset_ids = {e["dataset_id"] for e in entries if e}
    if len(dataset_ids) != 1:
        return None
    dataset_id = dataset_ids.pop()
    urls = {f.name: e["upload_url"] for f, e in zip(files, entries, strict=True) if e}
    keys = [f.resume_key(transport.url) for f in files]
    try:
        status = transport.request("GET", f"/v1/datasets/{dataset_id}").json().get("status")
    except NotFound:
        resume.update({}, drop=keys)
        return None
    if status != "uploading":
        return dataset_id, urls, {f.name: f.size for f in files}
    offsets = {}
    try:
        for f in files:
            offsets[f.name] = _head_offset(transport, urls[f.name], f.size)
    except (NotFound, Conflict):
        resume.update({}, drop=keys)
        return None
    return dataset_id, urls, offsets


def _send_file(
    transport: Transport,
    file: LocalFile,
    url: str,
    offset: int,
    options: UploadOptions,
    advance: Callable[[int], None],
) -> None:
    """Send ``file`` from ``offset`` to its end, resuming after transient failures."""
    failures = 0
    checksum_failures = 0
    with file.path.open("rb") as fh:
        while offset < file.size:
            fh.seek(offset)
            chunk = fh.read(min(options.chunk_bytes, file.size - offset))
            checksum = base64.b64encode(hashlib.sha256(chunk).digest()).decode("ascii")
            headers = {
                **_TUS,
                "Content-Type": "application/offset+octet-stream",
                "Upload-Offset": str(offset),
                "Upload-Checksum": f"sha256 {checksum}",
            }
            try:
                response = transport.request(
                    "PATCH", url, content=chunk, headers=headers, retry=False,
                    ok=(_CHECKSUM_MISMATCH,),
                )
            except (ServerUnreachable, Conflict, ApiError) as exc:
                transient = isinstance(exc, ServerUnreachable | Conflict) or (
                    isinstance(exc, ApiError) and exc.status >= 500
                )
                if not transient:
                    raise
                failures += 1
                if failures >= transport.retry.attempts:
                    raise UploadFailed(
                        f"{file.path}: upload stopped at byte {offset} of {file.size} after "
                        f"{failures} failed tries ({exc}); run the same upload again to resume"
                    ) from exc
                transport.sleep(transport.retry.delay_s(failures - 1))
                new_offset = _head_offset(transport, url, file.size)
                advance(new_offset - offset)
                offset = new_offset
                continue
            if response.status_code == _CHECKSUM_MISMATCH:
                checksum_failures += 1
                if checksum_failures >= 3:
                    raise UploadFailed(
                        f"{file.path}: the server rejected the chunk at byte {offset} three "
                        "times with a checksum mismatch; the data is corrupted on the way "
                        "(check the network or proxy)"
                    )
                continue
            failures = 0
            try:
                new_offset = int(response.headers["Upload-Offset"])
            except (KeyError, ValueError):
                new_offset = _head_offset(transport, url, file.size)
            if new_offset <= offset:
                raise UploadFailed(
                    f"{file.path}: the server acknowledged the chunk at byte {offset} without "
                    f"advancing (Upload-Offset {new_offset})"
                )
            advance(new_offset - offset)
            offset = new_offset
    file.check_unchanged()


_NOT_YET_READY = {
    "uploading": "waiting for the rest of its bytes",
    "probing": "checking the sha256 and the format",
    "verifying": "a worker is scanning every value",
}
"""The dataset statuses that may still become ``ready``, and what the server is doing."""


def wait_ready(transport: Transport, dataset_id: str, options: UploadOptions) -> dict[str, Any]:
    """Poll the dataset until it is ``ready`` (checked by the server, values scanned by a
    worker) and return its document; ``uploading``, ``probing`` and ``verifying`` are not yet
    ready. Raise :class:`DatasetInvalid` with the reason, :class:`IcgdError` after
    ``options.ready_timeout_s``."""
    deadline = time.monotonic() + options.ready_timeout_s
    pause = 0.05
    while True:
        document = transport.request("GET", f"/v1/datasets/{dataset_id}").json()
        status = document.get("status")
        if status == "ready":
            return document
        if status == "invalid":
            raise DatasetInvalid(dataset_id, str(document.get("reason") or "no reason"), document)
        if time.monotonic() > deadline:
            doing = _NOT_YET_READY.get(str(status), "in a state this client does not know")
            raise IcgdError(
                f"dataset {dataset_id} is still {status!r} after {options.ready_timeout_s:.0f} s "
                f"({doing}); check again with `icgd status`"
            )
        time.sleep(pause)
        pause = min(options.poll_interval_s, pause * 2)


def upload_files(
    transport: Transport,
    paths: Sequence[str | os.PathLike],
    *,
    name: str | None,
    metadata: dict[str, Any] | None,
    progress: bool,
    options: UploadOptions,
    resume: ResumeFile,
) -> dict[str, Any]:
    """Upload ``paths`` as one dataset (resuming an earlier attempt) and return the server's
    dataset document once it is ``ready`` (:func:`wait_ready`); raise
    :class:`DatasetInvalid` with the reason."""
    files = _local_files(paths, progress)
    resumed = _try_resume(transport, files, resume)
    if resumed is None:
        body = {
            "name": name or files[0].path.stem,
            "files": [{"name": f.name, "size": f.size, "sha256": f.sha256} for f in files],
            "metadata": dict(metadata or {}),
        }
        created = transport.request("POST", "/v1/datasets", json=body, retry=False).json()
        dataset_id = str(created["id"])
        urls = {k: transport.absolute(v) for k, v in _upload_urls(created, files).items()}
        offsets = {f.name: 0 for f in files}
        resume.update(
            {
                f.resume_key(transport.url): {"dataset_id": dataset_id, "upload_url": urls[f.name]}
                for f in files
            }
        )
    else:
        dataset_id, urls, offsets = resumed
    total = sum(f.size for f in files)
    with _bar(total, "upload", progress, initial=sum(offsets.values())) as bar:
        for f in files:
            _send_file(transport, f, urls[f.name], offsets[f.name], options, bar.update)
    keys = [f.resume_key(transport.url) for f in files]
    try:
        document = wait_ready(transport, dataset_id, options)
    except DatasetInvalid:
        resume.update({}, drop=keys)
        raise
    resume.update({}, drop=keys)
    return document
