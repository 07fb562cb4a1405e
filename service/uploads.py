"""tus 1.0 resumable uploads: core, creation, creation-with-upload, checksum (sha256, sha1),
termination and expiration, under ``/v1/uploads``.

A PATCH body is streamed to the upload's part file with ``request.stream()``: gathered into
blocks of ``write_buffer_bytes``, each written (and hashed) in a worker thread while the next
block arrives, fsynced, and only then acknowledged by a compare-and-set of the offset in the
job store. One writer per upload at a time (an exclusive ``flock`` on the part file); a chunk
that fails its checksum, overflows the declared length or is cut off while carrying a
checksum is truncated away, so the offset never covers bytes that were not verified.
"""

import asyncio
import base64
import binascii
import contextlib
import errno
import fcntl
import hashlib
import logging
import os
import re
import secrets
from datetime import UTC, datetime, timedelta
from email.utils import format_datetime
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request, Response
from starlette.requests import ClientDisconnect

from service.deps import CurrentUser, off_loop
from service.limits import MAX_HEADER_DIGITS, MAX_HEADER_INT
from service.problems import PROBLEM_RESPONSES, Problem
from service.state import ServiceState, StateDep
from worker.store import Dataset, DatasetStatus, NotFound, Upload

__all__ = [
    "CHECKSUM_ALGORITHMS",
    "TUS_EXTENSIONS",
    "TUS_VERSION",
    "create_file_upload",
    "expire_uploads",
    "router",
    "upload_url",
]

TUS_VERSION = "1.0.0"
TUS_EXTENSIONS = "creation,creation-with-upload,checksum,termination,expiration"
CHECKSUM_ALGORITHMS = ("sha256", "sha1")
_CHECKSUM_MISMATCH = 460
_OCTETS = "application/offset+octet-stream"
_DIGITS = re.compile(rf"[0-9]{{1,{MAX_HEADER_DIGITS}}}")
_log = logging.getLogger("icgd.service")

router = APIRouter(prefix="/v1/uploads", tags=["uploads (tus 1.0)"], responses=PROBLEM_RESPONSES)


def _request_header(name: str, description: str, required: bool = True, **schema: Any) -> dict:
    return {
        "name": name,
        "in": "header",
        "required": required,
        "description": description,
        "schema": schema or {"type": "string"},
    }


def _response_header(description: str, **schema: Any) -> dict:
    return {"description": description, "schema": schema or {"type": "string"}}


_TUS_RESUMABLE_PARAM = _request_header(
    "Tus-Resumable",
    f"The tus version the client speaks; must be {TUS_VERSION} (412 otherwise)",
    type="string",
    enum=[TUS_VERSION],
)
_HEADERS_DOC = {
    "Tus-Resumable": _response_header(
        "The tus version the server speaks", type="string", enum=[TUS_VERSION]
    ),
    "Upload-Offset": _response_header(
        "Bytes the server holds durably; resume from here", type="integer", minimum=0
    ),
    "Upload-Expires": _response_header("When an unfinished upload is deleted (HTTP date)"),
}


_TUS_ERRORS = {
    400: "A tus header is missing or malformed (the detail names it)",
    409: "The upload's state does not allow this (the detail says why and what to do)",
    410: "The upload expired; create it again",
    412: f"Tus-Resumable is missing or not {TUS_VERSION}",
    413: "More bytes than the upload's length or the server's limit",
    415: f"The body's Content-Type is not {_OCTETS}",
    460: "Upload-Checksum mismatch; nothing of the chunk was kept",
    507: "The server's disk is full; nothing of the chunk was kept",
}


def _tus_errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The documented error responses (problem documents) of a tus route."""
    return {code: {"description": _TUS_ERRORS[code]} for code in codes}


def _tus_openapi(*params: dict) -> dict[str, Any]:
    """``openapi_extra`` of a tus route: the ``Tus-Resumable`` request header and ``params``."""
    return {"parameters": [_TUS_RESUMABLE_PARAM, *params]}


def _tus_success(status: int, description: str, *names: str, **more: dict) -> dict:
    """The documented success response of a tus route, with its headers."""
    headers = {n: _HEADERS_DOC[n] for n in ("Tus-Resumable", *names)}
    headers.update(more)
    return {status: {"description": description, "headers": headers}}


def _tus_problem(status: int, detail: str, headers: dict[str, str] | None = None) -> Problem:
    return Problem(
        status, detail, slug="upload", headers={"Tus-Resumable": TUS_VERSION, **(headers or {})}
    )


def _require_tus(request: Request) -> None:
    version = request.headers.get("tus-resumable")
    if version != TUS_VERSION:
        raise Problem(
            412,
            f"send the header 'Tus-Resumable: {TUS_VERSION}' (got {version!r}); this server "
            f"speaks tus {TUS_VERSION} only",
            slug="upload",
            headers={"Tus-Version": TUS_VERSION, "Tus-Resumable": TUS_VERSION},
        )


def _http_date(when: datetime) -> str:
    return format_datetime(when.astimezone(UTC), usegmt=True)


def upload_url(request: Request, upload_id: str) -> str:
    """The absolute URL of an upload, as the client reached this server."""
    return str(request.url_for("tus_upload_head", upload_id=upload_id))


def _discovery_headers(state: ServiceState) -> dict[str, str]:
    return {
        "Tus-Resumable": TUS_VERSION,
        "Tus-Version": TUS_VERSION,
        "Tus-Extension": TUS_EXTENSIONS,
        "Tus-Max-Size": str(state.settings.max_upload_bytes),
        "Tus-Checksum-Algorithm": ",".join(CHECKSUM_ALGORITHMS),
    }


def _offset_headers(upload: Upload, offset: int) -> dict[str, str]:
    headers = {"Tus-Resumable": TUS_VERSION, "Upload-Offset": str(offset)}
    if upload.expires is not None and upload.completed is None:
        headers["Upload-Expires"] = _http_date(upload.expires)
    return headers


def _parse_metadata(header: str | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in (header or "").split(","):
        item = item.strip()
        if not item:
            continue
        key, _, value = item.partition(" ")
        try:
            out[key] = base64.b64decode(value.strip(), validate=True).decode("utf-8")
        except (binascii.Error, UnicodeDecodeError) as exc:
            raise _tus_problem(
                400, f"Upload-Metadata: the value of {key!r} is not base64-encoded UTF-8"
            ) from exc
    return out


def _parse_checksum(header: str | None) -> tuple[str, bytes] | None:
    if header is None:
        return None
    algorithm, _, encoded = header.strip().partition(" ")
    if algorithm not in CHECKSUM_ALGORITHMS:
        raise _tus_problem(
            400,
            f"Upload-Checksum: algorithm {algorithm!r} is not supported; use one of "
            f"{', '.join(CHECKSUM_ALGORITHMS)}",
        )
    try:
        return algorithm, base64.b64decode(encoded.strip(), validate=True)
    except binascii.Error as exc:
        raise _tus_problem(400, "Upload-Checksum: the digest is not valid base64") from exc


def _parse_int_header(request: Request, name: str) -> int | None:
    raw = request.headers.get(name)
    if raw is None:
        return None
    text = raw.strip()
    if not _DIGITS.fullmatch(text) or int(text) > MAX_HEADER_INT:
        shown = raw if len(raw) <= 40 else raw[:40] + "..."
        raise _tus_problem(
            400,
            f"{_header_name(name)}: must be a non-negative integer of at most "
            f"{MAX_HEADER_DIGITS} ASCII digits (0-9) not above {MAX_HEADER_INT}, got {shown!r}",
        )
    return int(text)


def _header_name(name: str) -> str:
    return "-".join(part.capitalize() for part in name.split("-"))


async def _owned_upload(state: ServiceState, upload_id: str, user: str) -> tuple[Upload, Dataset]:
    upload = await off_loop(state.store.get_upload, upload_id)
    dataset = None
    if upload is not None:
        dataset = await off_loop(state.store.get_dataset, upload.dataset_id, owner=user)
    if upload is None or dataset is None:
        raise _tus_problem(404, f"there is no upload {upload_id!r}")
    return upload, dataset


async def _complete_if_received(state: ServiceState, upload: Upload) -> Upload:
    """An upload holding all its bytes but not complete (the server stopped between the last
    chunk and its completion) is completed now, and its dataset finalized: clients that see
    ``Upload-Offset == Upload-Length`` send nothing more."""
    if upload.completed is not None or upload.offset != upload.length:
        return upload
    await state.complete_received(upload.dataset_id)
    return await off_loop(state.store.get_upload, upload.id) or upload


def _check_not_expired(upload: Upload) -> None:
    expires = upload.expires
    if upload.completed is None and expires is not None and expires < datetime.now(UTC):
        raise _tus_problem(
            410, f"upload {upload.id} expired at {_http_date(expires)}; create it again"
        )


async def create_file_upload(
    state: ServiceState, dataset: Dataset, entry: dict[str, Any]
) -> Upload:
    """Create the tus upload of one declared file of ``dataset`` (an empty part file)."""
    part = state.layout.uploads / f"{secrets.token_hex(16)}.part"
    await off_loop(_create_empty, part)
    expires = datetime.now(UTC) + timedelta(seconds=state.settings.upload_expiry_s)
    upload = await off_loop(
        state.store.create_upload,
        dataset.id,
        entry["name"],
        int(entry["size"]),
        entry.get("sha256"),
        str(part),
        expires,
    )
    if upload.length == 0:
        upload = await off_loop(state.store.complete_upload, upload.id)
        state.digests[upload.id] = hashlib.sha256().hexdigest()
    return upload


def _create_empty(path: Path) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    os.close(fd)


@router.options(
    "",
    status_code=204,
    summary="tus discovery",
    responses=_tus_success(
        204,
        "What this server speaks",
        **{
            "Tus-Version": _response_header("Supported tus versions"),
            "Tus-Extension": _response_header("Supported tus extensions"),
            "Tus-Max-Size": _response_header("Largest upload in bytes", type="integer"),
            "Tus-Checksum-Algorithm": _response_header("Supported Upload-Checksum algorithms"),
        },
    ),
)
@router.options("/{upload_id}", status_code=204, summary="tus discovery", include_in_schema=False)
async def tus_options(state: StateDep) -> Response:
    """The tus version, extensions, size limit and checksum algorithms of this server."""
    return Response(status_code=204, headers=_discovery_headers(state))


@router.post(
    "",
    status_code=201,
    summary="Create an upload for a declared file (tus creation)",
    openapi_extra=_tus_openapi(
        _request_header(
            "Upload-Length",
            "Size of the file in bytes (ASCII digits); must equal the declared size",
            type="integer",
            minimum=0,
        ),
        _request_header(
            "Upload-Metadata",
            "Comma-separated 'key base64(value)' pairs; 'dataset_id' and 'filename' required",
        ),
    ),
    responses={
        **_tus_success(
            201,
            "The upload exists at Location",
            "Upload-Offset",
            "Upload-Expires",
            Location=_response_header("The upload URL to PATCH and HEAD"),
        ),
        **_tus_errors(400, 409, 412, 413, 460, 507),
    },
)
async def tus_create(request: Request, state: StateDep, user: CurrentUser) -> Response:
    """Create (or restart) the upload of one file a dataset declared.

    ``Upload-Metadata`` must carry ``dataset_id`` and ``filename``; ``Upload-Length`` must equal
    the declared size. An unfinished earlier upload of the same file is discarded. A body with
    ``Content-Type: application/offset+octet-stream`` is the first chunk (creation-with-upload).
    """
    _require_tus(request)
    length = _parse_int_header(request, "upload-length")
    if length is None:
        raise _tus_problem(400, "Upload-Length is required (Upload-Defer-Length is not supported)")
    if length > state.settings.max_upload_bytes:
        raise _tus_problem(
            413, f"Upload-Length {length} exceeds Tus-Max-Size {state.settings.max_upload_bytes}"
        )
    metadata = _parse_metadata(request.headers.get("upload-metadata"))
    for key in ("dataset_id", "filename"):
        if not metadata.get(key):
            raise _tus_problem(
                400,
                f"Upload-Metadata must carry {key!r}; create the dataset with POST /v1/datasets "
                "and use the upload URLs it returns, or name its id and the file here",
            )
    dataset = await off_loop(state.store.get_dataset, metadata["dataset_id"], owner=user)
    if dataset is None:
        raise _tus_problem(404, f"there is no dataset {metadata['dataset_id']!r}")
    if dataset.status is not DatasetStatus.UPLOADING:
        raise _tus_problem(409, f"dataset {dataset.id} is {dataset.status}, not uploading")
    entry = next((f for f in dataset.files if f["name"] == metadata["filename"]), None)
    if entry is None:
        declared = ", ".join(f["name"] for f in dataset.files)
        raise _tus_problem(
            400, f"dataset {dataset.id} declares no file {metadata['filename']!r} ({declared})"
        )
    if int(entry["size"]) != length:
        raise _tus_problem(
            400,
            f"Upload-Length {length} differs from the size {entry['size']} declared for "
            f"{entry['name']!r}",
        )
    for old in await off_loop(state.store.list_uploads, dataset.id):
        if old.file_name != entry["name"]:
            continue
        if old.completed is not None:
            raise _tus_problem(
                409, f"{entry['name']!r} of dataset {dataset.id} is already uploaded"
            )
        await _terminate(state, old)
    upload = await create_file_upload(state, dataset, entry)
    location = upload_url(request, upload.id)
    offset = upload.offset
    if request.headers.get("content-type") == _OCTETS:
        offset = await _receive_chunk(request, state, upload, 0)
        upload = await off_loop(state.store.get_upload, upload.id) or upload
    if upload.completed is not None:
        await state.maybe_finalize(dataset.id)
    return Response(
        status_code=201, headers={"Location": location, **_offset_headers(upload, offset)}
    )


@router.head(
    "/{upload_id}",
    summary="Offset of an upload (tus core)",
    openapi_extra=_tus_openapi(),
    responses={
        **_tus_success(
            200,
            "The upload's offset and length",
            "Upload-Offset",
            "Upload-Expires",
            **{
                "Upload-Length": _response_header("Size of the file in bytes", type="integer"),
                "Upload-Metadata": _response_header("dataset_id and filename, base64-encoded"),
            },
        ),
        **_tus_errors(410, 412),
    },
)
async def tus_upload_head(
    upload_id: str, request: Request, state: StateDep, user: CurrentUser
) -> Response:
    """``Upload-Offset``: how many bytes the server holds durably; resume from there."""
    _require_tus(request)
    upload, dataset = await _owned_upload(state, upload_id, user)
    upload = await _complete_if_received(state, upload)
    _check_not_expired(upload)
    meta = ",".join(
        f"{k} {base64.b64encode(v.encode()).decode()}"
        for k, v in (("dataset_id", dataset.id), ("filename", upload.file_name))
    )
    headers = {
        **_offset_headers(upload, upload.offset),
        "Upload-Length": str(upload.length),
        "Upload-Metadata": meta,
        "Cache-Control": "no-store",
    }
    return Response(status_code=200, headers=headers)


@router.patch(
    "/{upload_id}",
    status_code=204,
    summary="Append bytes at the offset (tus core + checksum)",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {_OCTETS: {"schema": {"type": "string", "format": "binary"}}},
        },
        **_tus_openapi(
            _request_header(
                "Upload-Offset",
                "The offset the body starts at (ASCII digits); must equal the server's",
                type="integer",
                minimum=0,
            ),
            _request_header(
                "Upload-Checksum",
                "'sha256 <base64 digest>' (or sha1) of this chunk; verified before it is kept",
                required=False,
            ),
        ),
    },
    responses={
        **_tus_success(204, "The bytes are on disk", "Upload-Offset", "Upload-Expires"),
        **_tus_errors(400, 410, 412, 415, 507),
        409: {"description": "Upload-Offset differs from the server's offset"},
        413: {"description": "More bytes than Upload-Length"},
        460: {"description": "Upload-Checksum mismatch; the offset is unchanged"},
    },
)
async def tus_patch(
    upload_id: str, request: Request, state: StateDep, user: CurrentUser
) -> Response:
    """Append the body at ``Upload-Offset``; with ``Upload-Checksum`` the chunk is verified
    first (460 on mismatch, nothing kept). Answers the new offset once it is on disk."""
    _require_tus(request)
    if request.headers.get("content-type") != _OCTETS:
        raise _tus_problem(415, f"a PATCH body must have Content-Type: {_OCTETS}")
    offset = _parse_int_header(request, "upload-offset")
    if offset is None:
        raise _tus_problem(400, "Upload-Offset is required")
    upload, dataset = await _owned_upload(state, upload_id, user)
    upload = await _complete_if_received(state, upload)
    _check_not_expired(upload)
    new_offset = await _receive_chunk(request, state, upload, offset)
    upload = await off_loop(state.store.get_upload, upload.id) or upload
    if upload.completed is not None:
        await state.maybe_finalize(dataset.id)
    return Response(status_code=204, headers=_offset_headers(upload, new_offset))


@router.delete(
    "/{upload_id}",
    status_code=204,
    summary="Discard an unfinished upload (tus termination)",
    openapi_extra=_tus_openapi(),
    responses={
        **_tus_success(204, "The upload and its bytes are gone"),
        **_tus_errors(409, 412),
    },
)
async def tus_delete(
    upload_id: str, request: Request, state: StateDep, user: CurrentUser
) -> Response:
    """Delete an unfinished upload and its bytes; the file can be uploaded again with a tus
    creation request (``POST /v1/uploads``)."""
    _require_tus(request)
    upload, _ = await _owned_upload(state, upload_id, user)
    if upload.completed is not None:
        raise _tus_problem(409, f"upload {upload_id} is complete; delete its dataset instead")
    await _terminate(state, upload)
    return Response(status_code=204, headers={"Tus-Resumable": TUS_VERSION})


async def _terminate(state: ServiceState, upload: Upload) -> None:
    """Delete an upload and its part file (409 while a request is writing it)."""
    try:
        fd = await off_loop(_open_locked, Path(upload.path))
    except Problem as exc:
        if exc.status != 404:
            raise
        fd = None  # the bytes are already gone: forget the record
    try:
        with contextlib.suppress(NotFound):
            await off_loop(state.store.delete_upload, upload.id)
        await off_loop(Path(upload.path).unlink, missing_ok=True)
    finally:
        if fd is not None:
            os.close(fd)
    state.forget_upload(upload.id)


def _open_locked(path: Path) -> int:
    """Open a part file for writing with an exclusive lock, or raise 409 when another request
    holds it (404 when it is gone)."""
    try:
        fd = os.open(path, os.O_WRONLY)
    except FileNotFoundError as exc:
        raise _tus_problem(404, "the upload's bytes are gone; create the upload again") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError as exc:
        os.close(fd)
        raise _tus_problem(
            409, "another request is writing this upload; wait for it, then HEAD the offset"
        ) from exc
    return fd


class _Part:
    """Blocking writes into an open part file, hashing what is written."""

    def __init__(self, fd: int, start: int, hashers: list[Any]) -> None:
        self.fd = fd
        self.start = start
        self.end = start
        self.hashers = hashers

    def reset(self) -> None:
        os.ftruncate(self.fd, self.start)

    def write(self, blocks: list[bytes]) -> None:
        data = blocks[0] if len(blocks) == 1 else b"".join(blocks)
        view = memoryview(data)
        while view:
            n = os.pwrite(self.fd, view, self.end)
            view = view[n:]
            self.end += n
        for h in self.hashers:
            h.update(data)
        # Flush block by block while the next one arrives, so that the fsync before the
        # offset is acknowledged has little left to do (disk and network overlap).
        os.fdatasync(self.fd)

    def discard(self) -> None:
        os.ftruncate(self.fd, self.start)
        os.fsync(self.fd)

    def sync(self) -> None:
        os.fsync(self.fd)


class _TooLarge(Exception):
    pass


async def _stream(request: Request, part: _Part, limit: int, block_bytes: int) -> bool:
    """Copy the body into ``part`` (at most ``limit`` bytes); False if the client went away.

    Raises :class:`_TooLarge` past ``limit`` and ``OSError`` from the disk; every write that
    was started has finished when this returns or raises.
    """
    blocks: list[bytes] = []
    size = received = 0
    pending: asyncio.Future | None = None
    connected = True
    try:
        try:
            async for chunk in request.stream():
                if not chunk:
                    continue
                received += len(chunk)
                if received > limit:
                    raise _TooLarge
                blocks.append(chunk)
                size += len(chunk)
                if size >= block_bytes:
                    if pending is not None:
                        await pending
                    pending = asyncio.ensure_future(off_loop(part.write, blocks))
                    blocks, size = [], 0
        except ClientDisconnect:
            connected = False
        if pending is not None:
            await pending
            pending = None
        if blocks:
            await off_loop(part.write, blocks)
    finally:
        if pending is not None:
            with contextlib.suppress(Exception):
                await pending
    return connected


async def _receive_chunk(request: Request, state: ServiceState, upload: Upload, offset: int) -> int:
    """Receive one chunk of ``upload`` at ``offset``; the new durable offset."""
    if offset != upload.offset:
        raise _tus_problem(
            409,
            f"Upload-Offset {offset} does not match the server's offset {upload.offset}; "
            "send the bytes from there (HEAD tells the offset)",
            headers={"Upload-Offset": str(upload.offset)},
        )
    if upload.completed is not None:
        return upload.offset
    declared = _parse_int_header(request, "content-length")
    room = upload.length - offset
    if declared is not None and declared > room:
        raise _tus_problem(
            413,
            f"the chunk of {declared} bytes at offset {offset} runs past Upload-Length "
            f"{upload.length} ({room} bytes remain)",
        )
    checksum = _parse_checksum(request.headers.get("upload-checksum"))
    fd = await off_loop(_open_locked, Path(upload.path))
    try:
        current = await off_loop(state.store.get_upload, upload.id)
        if current is None or current.offset != offset:
            now = None if current is None else current.offset
            raise _tus_problem(
                409,
                f"the upload moved on to offset {now} meanwhile; HEAD it and resume from there",
                headers={} if now is None else {"Upload-Offset": str(now)},
            )
        cached = state.running_hashes.get(upload.id)
        if cached is not None and cached[0] == offset:
            file_hash = cached[1].copy()
        elif offset == 0:
            file_hash = hashlib.sha256()
        else:
            file_hash = None
        chunk_hash = hashlib.new(checksum[0]) if checksum else None
        hashers = [h for h in (file_hash, chunk_hash) if h is not None]
        part = _Part(fd, offset, hashers)
        await off_loop(part.reset)
        try:
            connected = await _stream(request, part, room, state.settings.write_buffer_bytes)
        except _TooLarge:
            await off_loop(part.discard)
            raise _tus_problem(
                413,
                f"the chunk at offset {offset} runs past Upload-Length {upload.length}; nothing "
                "of it was kept",
                headers={"Upload-Offset": str(offset)},
            ) from None
        except OSError as exc:
            await off_loop(part.discard)
            full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
            if not full:
                _log.error("writing upload %s failed", upload.id, exc_info=exc)
            raise _tus_problem(
                507 if full else 500,
                ("the server's disk is full" if full else "the server could not write the chunk")
                + f"; nothing of the chunk at offset {offset} was kept, retry later",
                headers={"Upload-Offset": str(offset)},
            ) from exc
        if chunk_hash is not None:
            if not connected:  # an unverifiable partial chunk is not kept
                await off_loop(part.discard)
                return offset
            if chunk_hash.digest() != checksum[1]:
                await off_loop(part.discard)
                raise _tus_problem(
                    _CHECKSUM_MISMATCH,
                    f"Upload-Checksum mismatch: the {checksum[0]} of the {part.end - offset} "
                    f"bytes received at offset {offset} is "
                    f"{base64.b64encode(chunk_hash.digest()).decode()}, not "
                    f"{base64.b64encode(checksum[1]).decode()}; nothing was kept, resend the chunk",
                    headers={"Upload-Offset": str(offset)},
                )
        await off_loop(part.sync)
        new_offset = part.end
        if new_offset != offset:
            if not await off_loop(state.store.advance_upload, upload.id, offset, new_offset):
                raise _tus_problem(409, "the upload moved on meanwhile; HEAD it and resume")
            if file_hash is not None:
                state.running_hashes[upload.id] = (new_offset, file_hash)
        if new_offset == upload.length:
            await off_loop(state.store.complete_upload, upload.id)
            entry = state.running_hashes.pop(upload.id, None)
            if entry is not None and entry[0] == upload.length:
                state.digests[upload.id] = entry[1].hexdigest()
        return new_offset
    finally:
        os.close(fd)


async def expire_uploads(state: ServiceState) -> list[str]:
    """Delete every unfinished upload past its ``Upload-Expires`` (and its bytes); the ids.

    An upload a request is writing right now is left for the next sweep.
    """
    expired = await off_loop(state.store.expired_uploads, datetime.now(UTC))
    removed = []
    for upload in expired:
        try:
            await _terminate(state, upload)
        except Problem:  # being written right now: the next sweep takes it
            continue
        removed.append(upload.id)
    return removed
