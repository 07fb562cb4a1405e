"""Datasets: declare files and get one tus upload URL each, or register a server-side file.

A dataset is a set of files with roles (``icgd_core.io.fileset``): exactly one ``data`` file
(the one the readers open), its ``header`` (a Merlin ``.hdr`` of the same stem beside its
``.mib``) and ``companion`` files the uploader keeps with it (never read). Roles are inferred
from the names or given in ``files[i].role``; a file that would play no role is refused (422
naming it) when the dataset is declared. The record lists the data file first.

``metadata["data"]``, when present, is a ``DataConfig`` (where the patterns are inside the
file, the scan shape of a frame stack, ...) used by the format probe and, unless a job's
config names its own ``data`` section, by the jobs on this dataset.
"""

import shutil
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, Self

from fastapi import APIRouter, Query, Request, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from icgd_core.config import DataConfig, DataFormat
from icgd_core.io import DatasetError
from icgd_core.io.fileset import FileRole, FileSetError, assign_roles, data_file
from service.deps import CurrentUser, off_loop
from service.limits import MAX_METADATA_BYTES, MAX_PAGE_LIMIT, MAX_PAGE_OFFSET, bounded_json
from service.problems import PROBLEM_RESPONSES, FieldError, Problem, validation_problem
from service.quotas import check_quotas
from service.sources import resolve_source, source_files
from service.state import ServiceState, StateDep
from service.uploads import create_file_upload, upload_url
from worker.store import Dataset, DatasetStatus, Upload
from worker.store.layout import check_file_name, new_key, path_names, scrub_paths

__all__ = [
    "DatasetCreate",
    "DatasetDocument",
    "DatasetFileDocument",
    "DatasetList",
    "FileDeclaration",
    "SourceSpec",
    "dataset_document",
    "router",
]

router = APIRouter(prefix="/v1/datasets", tags=["datasets"], responses=PROBLEM_RESPONSES)

_MAX_FILES = 64


class FileDeclaration(BaseModel):
    """One file the client is about to upload."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=255)
    """Bare file name (no folders): letters, digits and ``._+=@-``."""
    size: int = Field(ge=0)
    """Exact size in bytes."""
    sha256: str = Field(pattern=r"^[0-9a-fA-F]{64}$")
    """Hex sha256 of the whole file; verified once the last byte arrives."""
    role: FileRole | None = None
    """``data`` (the file the readers open: exactly one), ``header`` (a Merlin ``.hdr`` beside
    the ``.mib`` of the same stem) or ``companion`` (kept with the dataset, never read); left
    out, it is inferred from the names."""

    @field_validator("name")
    @classmethod
    def _safe_name(cls, name: str) -> str:
        problem = check_file_name(name)
        if problem is not None:
            raise ValueError(problem)
        return name

    @field_validator("sha256")
    @classmethod
    def _lower(cls, digest: str) -> str:
        return digest.lower()


class SourceSpec(BaseModel):
    """A file (or zarr folder) the server can read, under one of its allowed source roots."""

    model_config = ConfigDict(extra="forbid")

    path: str = Field(min_length=1, max_length=4096)
    """Absolute path on the server."""


class DatasetCreate(BaseModel):
    """``files`` to upload, or one server-side ``source``."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=200)
    """Human-readable name."""
    files: list[FileDeclaration] = Field(default_factory=list, max_length=_MAX_FILES)
    """The files to upload, in any order: exactly one data file (an HDF5/EMD, .npy or Merlin
    .mib by its name, or the one with role ``data``), its header and companions."""
    metadata: dict[str, Any] = Field(default_factory=dict)
    """Free-form metadata; ``metadata.data`` (a DataConfig) tells the probe how to read it."""
    source: SourceSpec | None = None
    """Register a server-side file instead of uploading (no copy is made)."""

    @field_validator("metadata")
    @classmethod
    def _bounded_metadata(cls, metadata: dict[str, Any]) -> dict[str, Any]:
        bounded_json(metadata, MAX_METADATA_BYTES, "metadata", "keep large data in the files")
        return metadata

    @model_validator(mode="after")
    def _files_or_source(self) -> Self:
        if self.source is None and not self.files:
            raise ValueError("give the files to upload, or a server-side source")
        if self.source is not None and self.files:
            raise ValueError("give either files or source, not both")
        names = [f.name for f in self.files]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"file names must be unique; {twice[0]!r} appears twice")
        return self


class DatasetFileDocument(BaseModel):
    """One file of a dataset and the state of its upload."""

    name: str
    size: int
    sha256: str | None
    role: FileRole | None
    """``data``, ``header`` or ``companion`` (none: a file of a dataset created before roles)."""
    upload_url: str | None
    """tus URL to PATCH the bytes to (none for a registered server-side file)."""
    offset: int
    """Bytes the server holds durably."""
    complete: bool


class DatasetDocument(BaseModel):
    """A dataset as the API shows it."""

    id: str
    name: str
    owner: str
    status: DatasetStatus
    """``uploading`` → ``probing`` (sha256 check, format probe) → ``verifying`` (a worker
    scans every value; jobs may already be submitted, they start once it is ``ready``) →
    ``ready`` | ``invalid``."""
    reason: str | None
    """Why the dataset is ``invalid``, and what to do."""
    info: dict[str, Any] | None
    """The format probe's findings (format, shape, dtype, scan and detector shape); once
    ``ready``, ``values_checked`` is true (the worker's value scan found nothing wrong)."""
    files: list[DatasetFileDocument]
    metadata: dict[str, Any]
    created: datetime
    updated: datetime
    links: dict[str, str]


class DatasetList(BaseModel):
    """One page of datasets, newest first."""

    items: list[DatasetDocument]
    limit: int
    offset: int
    links: dict[str, str]


def dataset_document(request: Request, dataset: Dataset, uploads: list[Upload]) -> DatasetDocument:
    """The API view of a dataset and its uploads."""
    by_name = {u.file_name: u for u in uploads}
    files = []
    legacy = not any(e.get("role") for e in dataset.files)
    for i, entry in enumerate(dataset.files):
        role = entry.get("role") or (FileRole.DATA if legacy and i == 0 else None)
        upload = by_name.get(entry["name"])
        registered = upload is None and dataset.status is not DatasetStatus.UPLOADING
        done = registered or (upload is not None and upload.completed is not None)
        files.append(
            DatasetFileDocument(
                name=entry["name"],
                size=int(entry["size"]),
                sha256=entry.get("sha256"),
                role=role,
                upload_url=None if upload is None else upload_url(request, upload.id),
                offset=int(entry["size"]) if done else (0 if upload is None else upload.offset),
                complete=done,
            )
        )
    names = path_names(dataset.files)
    names.update(path_names({"path": u.path, "name": u.file_name} for u in uploads))
    info = None if dataset.info is None else scrub_paths(dataset.info, names)
    if info is not None and "path" in info:
        info["path"] = _data_name(dataset.files)
    return DatasetDocument(
        id=dataset.id,
        name=dataset.name,
        owner=dataset.owner,
        status=dataset.status,
        reason=None if dataset.reason is None else scrub_paths(dataset.reason, names),
        info=info,
        files=files,
        metadata=dataset.metadata,
        created=dataset.created,
        updated=dataset.updated,
        links={"self": str(request.url_for("get_dataset", dataset_id=dataset.id))},
    )


def _data_name(files: list[dict[str, Any]]) -> str | None:
    """The user's name of the dataset's data file (none when the record has no data file)."""
    try:
        return str(data_file(files)["name"])
    except DatasetError:
        return None


def _check_data_hints(metadata: dict[str, Any]) -> None:
    if "data" not in metadata:
        return
    try:
        DataConfig.model_validate(metadata["data"])
    except ValidationError as exc:
        errors = [
            FieldError(loc=list(e["loc"]), msg=e["msg"], type=e["type"]) for e in exc.errors()
        ]
        raise validation_problem(errors, prefix=("body", "metadata", "data")) from None


def _data_format(metadata: dict[str, Any]) -> DataFormat:
    data = metadata.get("data")
    value = data.get("format") if isinstance(data, dict) else None
    try:
        return DataFormat(value) if value else DataFormat.AUTO
    except ValueError:  # _check_data_hints has refused it already
        return DataFormat.AUTO


def _assign_roles(body: "DatasetCreate") -> list[FileRole]:
    """The role of each declared file, or a 422 naming the file that has none (or the wrong
    one), at ``files.<i>.role`` (``files.<i>.name`` when the name is what must change)."""
    try:
        return assign_roles(
            [f.name for f in body.files],
            [f.role for f in body.files],
            data_format=_data_format(body.metadata),
        )
    except FileSetError as exc:
        loc: list[str | int] = ["files", exc.index, exc.field]
        error = FieldError(loc=loc, msg=str(exc), type="file_role")
        raise validation_problem([error], prefix=("body",)) from None


def _with_roles(files: list[dict[str, Any]], roles: list[FileRole]) -> list[dict[str, Any]]:
    """The record's files with their roles, the data file first (then the others in the
    order declared), so that a reader of ``files[0]`` still finds the data file."""
    tagged = [{**entry, "role": role.value} for entry, role in zip(files, roles, strict=True)]
    return sorted(tagged, key=lambda e: e["role"] != FileRole.DATA)


@router.post(
    "",
    status_code=201,
    response_model=DatasetDocument,
    summary="Create a dataset (one tus upload URL per file) or register a server-side file",
    responses={
        403: {"description": "source outside the allowed roots"},
        413: {"description": "a file, the user's datasets or the request are too large"},
        507: {"description": "not enough free disk space, or the server's quota is full"},
    },
)
async def create_dataset(
    body: DatasetCreate, request: Request, response: Response, state: StateDep, user: CurrentUser
) -> DatasetDocument:
    """Declare the files (name, size, sha256) and PATCH each to its ``upload_url`` with tus;
    after the last byte the dataset is ``verifying`` (or ``invalid`` with the reason), then
    ``ready`` once a worker has scanned its values."""
    _check_data_hints(body.metadata)
    if body.source is not None:
        path, size = await off_loop(resolve_source, state, body.source.path)
        files = await off_loop(source_files, path, size)
        async with state.quota_lock:
            sizes = [("source.path", f["name"], int(f["size"])) for f in files]
            await check_quotas(state, user, sizes)
            dataset = await off_loop(
                state.store.create_dataset, user, body.name, files, body.metadata
            )
        dataset = await off_loop(state.store.update_dataset, dataset.id, DatasetStatus.PROBING)
        state.spawn(state.verify(dataset.id))
        uploads: list[Upload] = []
    else:
        roles = _assign_roles(body)
        async with state.quota_lock:
            sizes = [(f"files.{i}.size", f.name, f.size) for i, f in enumerate(body.files)]
            await check_quotas(state, user, sizes)
            need = sum(f.size for f in body.files)
            free = (await off_loop(shutil.disk_usage, state.layout.root)).free
            if need > free:
                raise Problem(
                    507,
                    f"the server has {free} bytes free, the files need {need}; try again later",
                    slug="insufficient-storage",
                )
            key = new_key()
            # Each file keeps its declared name in the dataset's own folder: the readers find a
            # header beside its data file by that name, and never look outside the folder.
            files = _with_roles(
                [
                    {
                        "name": f.name,
                        "size": f.size,
                        "sha256": f.sha256,
                        "path": str(state.layout.dataset_file(key, f.name)),
                    }
                    for f in body.files
                ],
                roles,
            )
            dataset = await off_loop(
                state.store.create_dataset, user, body.name, files, body.metadata
            )
        uploads = [await create_file_upload(state, dataset, entry) for entry in files]
        await state.maybe_finalize(dataset.id)
        current = await off_loop(state.store.get_dataset, dataset.id)
        dataset = dataset if current is None else current
    response.headers["Location"] = str(request.url_for("get_dataset", dataset_id=dataset.id))
    return dataset_document(request, dataset, uploads)


@router.get("", response_model=DatasetList, summary="List your datasets")
async def list_datasets(
    request: Request,
    state: StateDep,
    user: CurrentUser,
    status: DatasetStatus | None = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE_LIMIT)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_PAGE_OFFSET)] = 0,
) -> DatasetList:
    """Newest first; ``Link: rel="next"`` while there may be more."""
    rows = await off_loop(
        state.store.list_datasets, owner=user, status=status, limit=limit, offset=offset
    )
    items = []
    for ds in rows:
        items.append(dataset_document(request, ds, await off_loop(state.store.list_uploads, ds.id)))
    links = {}
    if len(rows) == limit:
        links["next"] = str(request.url.include_query_params(offset=offset + limit))
    return DatasetList(items=items, limit=limit, offset=offset, links=links)


async def _owned(state: ServiceState, dataset_id: str, user: str) -> Dataset:
    dataset = await off_loop(state.store.get_dataset, dataset_id, owner=user)
    if dataset is None:
        raise Problem(404, f"there is no dataset {dataset_id!r}", slug="not-found")
    return dataset


@router.get("/{dataset_id}", response_model=DatasetDocument, summary="A dataset and its uploads")
async def get_dataset(
    dataset_id: str, request: Request, state: StateDep, user: CurrentUser
) -> DatasetDocument:
    """Poll this after the last PATCH: ``probing`` → ``verifying`` → ``ready``, or ``invalid``
    (see ``reason``) at either step."""
    dataset = await _owned(state, dataset_id, user)
    uploads = await off_loop(state.store.list_uploads, dataset.id)
    if dataset.status is DatasetStatus.UPLOADING and any(
        u.completed is None and u.offset == u.length for u in uploads
    ):  # every byte is here but the server stopped before completing: complete it now
        await state.complete_received(dataset.id)
        dataset = await _owned(state, dataset_id, user)
        uploads = await off_loop(state.store.list_uploads, dataset.id)
    return dataset_document(request, dataset, uploads)


@router.delete("/{dataset_id}", status_code=204, summary="Delete a dataset and its files")
async def delete_dataset(dataset_id: str, state: StateDep, user: CurrentUser) -> Response:
    """Refused (409) while a queued or running job uses it. A registered server-side file is
    never deleted, only forgotten."""
    dataset = await _owned(state, dataset_id, user)
    uploads = await off_loop(state.store.list_uploads, dataset.id)
    await off_loop(state.store.delete_dataset, dataset.id)
    for upload in uploads:
        state.forget_upload(upload.id)
    await off_loop(_remove_files, state, dataset, uploads)
    return Response(status_code=204)


def _remove_files(state: ServiceState, dataset: Dataset, uploads: list[Upload]) -> None:
    datasets_root = state.layout.datasets.resolve()
    uploads_root = state.layout.uploads.resolve()
    for upload in uploads:
        part = Path(upload.path).resolve()
        if uploads_root in part.parents:
            part.unlink(missing_ok=True)
    for entry in dataset.files:
        folder = Path(entry["path"]).resolve().parent
        if datasets_root in folder.parents:  # never touch a registered server-side file
            shutil.rmtree(folder, ignore_errors=True)
