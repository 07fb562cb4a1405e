"""tus 1.0 resumable uploads: core, creation, creation-with-upload, checksum (sha256, sha1),
termination and expiration, under ``/v1/uploads``.

The routes are here; the protocol's headers and problems are in :mod:`service.tus`, and the
receiving of one PATCH body (streamed to the part file, hashed, fsynced, then acknowledged by
a compare-and-set of the offset in the job store; one writer per upload at a time) in
:mod:`service.upload_chunks`.
"""

import base64
import contextlib
import hashlib
import os
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request, Response

from service.deps import CurrentUser, off_loop
from service.problems import PROBLEM_RESPONSES, Problem
from service.state import ServiceState, StateDep
from service.tus import (
    OCTETS,
    TUS_VERSION,
    check_not_expired,
    discovery_headers,
    offset_headers,
    parse_int_header,
    parse_metadata,
    request_header,
    require_tus,
    response_header,
    tus_errors,
    tus_openapi,
    tus_problem,
    tus_success,
)
from service.upload_chunks import open_locked, receive_chunk
from worker.store import Dataset, DatasetStatus, NotFound, Upload

__all__ = ["create_file_upload", "expire_uploads", "router", "upload_url"]

router = APIRouter(prefix="/v1/uploads", tags=["uploads (tus 1.0)"], responses=PROBLEM_RESPONSES)


def upload_url(request: Request, upload_id: str) -> str:
    """The absolute URL of an upload, as the client reached this server."""
    return str(request.url_for("tus_upload_head", upload_id=upload_id))


async def _owned_upload(state: ServiceState, upload_id: str, user: str) -> tuple[Upload, Dataset]:
    upload = await off_loop(state.store.get_upload, upload_id)
    dataset = None
    if upload is not None:
        dataset = await off_loop(state.store.get_dataset, upload.dataset_id, owner=user)
    if upload is None or dataset is None:
        raise tus_problem(404, f"there is no upload {upload_id!r}")
    return upload, dataset


async def _complete_if_received(state: ServiceState, upload: Upload) -> Upload:
    """An upload holding all its bytes but not complete (the server stopped between the last
    chunk and its completion) is completed now, and its dataset finalized: clients that see
    ``Upload-Offset == Upload-Length`` send nothing more."""
    if upload.completed is not None or upload.offset != upload.length:
        return upload
    await state.complete_received(upload.dataset_id)
    return await _refreshed(state, upload)


async def _refreshed(state: ServiceState, upload: Upload) -> Upload:
    """The upload's current record (``upload`` itself if it is gone meanwhile)."""
    current = await off_loop(state.store.get_upload, upload.id)
    return upload if current is None else current


async def create_file_upload(
    state: ServiceState, dataset: Dataset, entry: dict[str, Any]
) -> Upload:
    """Create the tus upload of one declared file of ``dataset`` (an empty part file)."""
    part = state.layout.new_part_file()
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
    responses=tus_success(
        204,
        "What this server speaks",
        **{
            "Tus-Version": response_header("Supported tus versions"),
            "Tus-Extension": response_header("Supported tus extensions"),
            "Tus-Max-Size": response_header("Largest upload in bytes", type="integer"),
            "Tus-Checksum-Algorithm": response_header("Supported Upload-Checksum algorithms"),
        },
    ),
)
@router.options("/{upload_id}", status_code=204, summary="tus discovery", include_in_schema=False)
async def tus_options(state: StateDep) -> Response:
    """The tus version, extensions, size limit and checksum algorithms of this server."""
    return Response(status_code=204, headers=discovery_headers(state.settings.max_upload_bytes))


@router.post(
    "",
    status_code=201,
    summary="Create an upload for a declared file (tus creation)",
    openapi_extra=tus_openapi(
        request_header(
            "Upload-Length",
            "Size of the file in bytes (ASCII digits); must equal the declared size",
            type="integer",
            minimum=0,
        ),
        request_header(
            "Upload-Metadata",
            "Comma-separated 'key base64(value)' pairs; 'dataset_id' and 'filename' required",
        ),
    ),
    responses={
        **tus_success(
            201,
            "The upload exists at Location",
            "Upload-Offset",
            "Upload-Expires",
            Location=response_header("The upload URL to PATCH and HEAD"),
        ),
        **tus_errors(400, 409, 412, 413, 460, 507),
    },
)
async def tus_create(request: Request, state: StateDep, user: CurrentUser) -> Response:
    """Create (or restart) the upload of one file a dataset declared.

    ``Upload-Metadata`` must carry ``dataset_id`` and ``filename``; ``Upload-Length`` must equal
    the declared size. An unfinished earlier upload of the same file is discarded. A body with
    ``Content-Type: application/offset+octet-stream`` is the first chunk (creation-with-upload).
    """
    require_tus(request)
    length = parse_int_header(request, "upload-length")
    if length is None:
        raise tus_problem(400, "Upload-Length is required (Upload-Defer-Length is not supported)")
    if length > state.settings.max_upload_bytes:
        raise tus_problem(
            413, f"Upload-Length {length} exceeds Tus-Max-Size {state.settings.max_upload_bytes}"
        )
    metadata = parse_metadata(request.headers.get("upload-metadata"))
    for key in ("dataset_id", "filename"):
        if not metadata.get(key):
            raise tus_problem(
                400,
                f"Upload-Metadata must carry {key!r}; create the dataset with POST /v1/datasets "
                "and use the upload URLs it returns, or name its id and the file here",
            )
    dataset = await off_loop(state.store.get_dataset, metadata["dataset_id"], owner=user)
    if dataset is None:
        raise tus_problem(404, f"there is no dataset {metadata['dataset_id']!r}")
    if dataset.status is not DatasetStatus.UPLOADING:
        raise tus_problem(409, f"dataset {dataset.id} is {dataset.status}, not uploading")
    entry = next((f for f in dataset.files if f["name"] == metadata["filename"]), None)
    if entry is None:
        declared = ", ".join(f["name"] for f in dataset.files)
        raise tus_problem(
            400, f"dataset {dataset.id} declares no file {metadata['filename']!r} ({declared})"
        )
    if int(entry["size"]) != length:
        raise tus_problem(
            400,
            f"Upload-Length {length} differs from the size {entry['size']} declared for "
            f"{entry['name']!r}",
        )
    for old in await off_loop(state.store.list_uploads, dataset.id):
        if old.file_name != entry["name"]:
            continue
        if old.completed is not None:
            raise tus_problem(
                409, f"{entry['name']!r} of dataset {dataset.id} is already uploaded"
            )
        await _terminate(state, old)
    upload = await create_file_upload(state, dataset, entry)
    location = upload_url(request, upload.id)
    offset = upload.offset
    if request.headers.get("content-type") == OCTETS:
        offset = await receive_chunk(request, state, upload, 0)
        upload = await _refreshed(state, upload)
    if upload.completed is not None:
        await state.maybe_finalize(dataset.id)
    return Response(
        status_code=201, headers={"Location": location, **offset_headers(upload, offset)}
    )


@router.head(
    "/{upload_id}",
    summary="Offset of an upload (tus core)",
    openapi_extra=tus_openapi(),
    responses={
        **tus_success(
            200,
            "The upload's offset and length",
            "Upload-Offset",
            "Upload-Expires",
            **{
                "Upload-Length": response_header("Size of the file in bytes", type="integer"),
                "Upload-Metadata": response_header("dataset_id and filename, base64-encoded"),
            },
        ),
        **tus_errors(410, 412),
    },
)
async def tus_upload_head(
    upload_id: str, request: Request, state: StateDep, user: CurrentUser
) -> Response:
    """``Upload-Offset``: how many bytes the server holds durably; resume from there."""
    require_tus(request)
    upload, dataset = await _owned_upload(state, upload_id, user)
    upload = await _complete_if_received(state, upload)
    check_not_expired(upload)
    meta = ",".join(
        f"{k} {base64.b64encode(v.encode()).decode()}"
        for k, v in (("dataset_id", dataset.id), ("filename", upload.file_name))
    )
    headers = {
        **offset_headers(upload, upload.offset),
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
            "content": {OCTETS: {"schema": {"type": "string", "format": "binary"}}},
        },
        **tus_openapi(
            request_header(
                "Upload-Offset",
                "The offset the body starts at (ASCII digits); must equal the server's",
                type="integer",
                minimum=0,
            ),
            request_header(
                "Upload-Checksum",
                "'sha256 <base64 digest>' (or sha1) of this chunk; verified before it is kept",
                required=False,
            ),
        ),
    },
    responses={
        **tus_success(204, "The bytes are on disk", "Upload-Offset", "Upload-Expires"),
        **tus_errors(400, 410, 412, 415, 507),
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
    require_tus(request)
    if request.headers.get("content-type") != OCTETS:
        raise tus_problem(415, f"a PATCH body must have Content-Type: {OCTETS}")
    offset = parse_int_header(request, "upload-offset")
    if offset is None:
        raise tus_problem(400, "Upload-Offset is required")
    upload, dataset = await _owned_upload(state, upload_id, user)
    upload = await _complete_if_received(state, upload)
    check_not_expired(upload)
    new_offset = await receive_chunk(request, state, upload, offset)
    upload = await _refreshed(state, upload)
    if upload.completed is not None:
        await state.maybe_finalize(dataset.id)
    return Response(status_code=204, headers=offset_headers(upload, new_offset))


@router.delete(
    "/{upload_id}",
    status_code=204,
    summary="Discard an unfinished upload (tus termination)",
    openapi_extra=tus_openapi(),
    responses={
        **tus_success(204, "The upload and its bytes are gone"),
        **tus_errors(409, 412),
    },
)
async def tus_delete(
    upload_id: str, request: Request, state: StateDep, user: CurrentUser
) -> Response:
    """Delete an unfinished upload and its bytes; the file can be uploaded again with a tus
    creation request (``POST /v1/uploads``)."""
    require_tus(request)
    upload, _ = await _owned_upload(state, upload_id, user)
    if upload.completed is not None:
        raise tus_problem(409, f"upload {upload_id} is complete; delete its dataset instead")
    await _terminate(state, upload)
    return Response(status_code=204, headers={"Tus-Resumable": TUS_VERSION})


async def _terminate(state: ServiceState, upload: Upload) -> None:
    """Delete an upload and its part file (409 while a request is writing it)."""
    try:
        fd = await off_loop(open_locked, Path(upload.path))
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
