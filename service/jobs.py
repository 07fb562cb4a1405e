"""Jobs: submit a reconstruction, follow it (status document with ETag, Server-Sent Events),
cancel and delete it. The service only enqueues; worker processes run the jobs."""

import asyncio
import hashlib
import json
import shutil
import time
from collections.abc import AsyncIterator
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, ConfigDict, Field, field_validator

from icgd_core.config import ConfigError, DataConfig, ReconstructionConfig, check_geometry
from icgd_core.io.fileset import data_file
from icgd_core.memory import check_job_memory, default_memory_limit_bytes
from service.deps import CurrentUser, off_loop
from service.ingest import data_config_of
from service.limits import MAX_LABELS_BYTES, MAX_PAGE_LIMIT, MAX_PAGE_OFFSET, bounded_json
from service.problems import PROBLEM_RESPONSES, FieldError, Problem, validation_problem
from service.settings import Settings
from service.state import ServiceState, StateDep
from worker.probe_runner import probe_limits, run_probe
from worker.store import (
    Dataset,
    DatasetStatus,
    ErrorKind,
    Job,
    JobStatus,
    StageProgress,
    StageStatus,
)

__all__ = [
    "JobCreate",
    "JobDocument",
    "JobErrorDocument",
    "JobList",
    "StageDocument",
    "StageMetricsDocument",
    "job_document",
    "router",
]

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], responses=PROBLEM_RESPONSES)

_Label = str | int | float | bool


class JobCreate(BaseModel):
    """A reconstruction of one ready dataset."""

    model_config = ConfigDict(extra="forbid")

    dataset_id: str = Field(min_length=1, max_length=64)
    """A ``ready`` dataset of yours, or a ``verifying`` one (the job starts once it is
    ready, and fails if it turns out invalid)."""
    config: ReconstructionConfig
    """The reconstruction config (``GET /v1/config-schema``); a missing ``data`` section is
    taken from the dataset's ``metadata.data``."""
    labels: dict[Annotated[str, Field(max_length=64)], _Label] = Field(
        default_factory=dict, max_length=32
    )
    """Free-form labels for your own bookkeeping (at most 16 KiB as compact JSON)."""

    @field_validator("labels")
    @classmethod
    def _bounded_labels(cls, labels: dict[str, _Label]) -> dict[str, _Label]:
        bounded_json(
            labels,
            MAX_LABELS_BYTES,
            "labels",
            "keep labels short (large data belongs in the dataset's files)",
        )
        return labels


class StageMetricsDocument(BaseModel):
    """The metrics of a stage's last iteration (null until it reported, or not finite)."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    error: float | None
    """The error metric Σ(|Ψ|−√I)²/ΣI."""
    position_update_rms_A: float | None
    """RMS length of the position update applied in that iteration, Å."""


class StageDocument(BaseModel):
    """Progress of one stage of the workflow (a `worker.store.StageProgress`)."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    name: str
    """``calibration``, ``stage1`` … ``stage4``."""
    title: str | None
    """What the stage does, for people (the workflow's title in this job's mode)."""
    status: StageStatus
    """``pending``, ``running`` or ``done``."""
    iteration: int = Field(ge=0)
    """Iterations of this stage done."""
    iterations_total: int = Field(ge=0)
    """Iterations this stage runs."""
    metrics: StageMetricsDocument
    started: str | None
    """When the stage started (ISO 8601, UTC), if it did."""
    finished: str | None
    """When it finished (ISO 8601, UTC), if it did."""

    @classmethod
    def of(cls, stage: StageProgress) -> "StageDocument":
        """The API view of one stage of a job's progress record."""
        return cls.model_validate(stage.to_json())


class JobErrorDocument(BaseModel):
    """Why a job failed."""

    kind: ErrorKind
    """``user_error`` (fix the input), ``system_error`` or ``worker_lost``."""
    detail: str


class JobDocument(BaseModel):
    """The status document of a job (its ``ETag`` changes whenever any field does)."""

    id: str
    status: JobStatus
    progress: float
    """Fraction of the iterations done, 0–1."""
    stage: str | None
    stages: list[StageDocument]
    message: str | None
    eta_s: float | None
    error: JobErrorDocument | None
    attempt: int
    max_attempts: int
    cancel_requested: bool
    created: datetime
    started: datetime | None
    updated: datetime
    finished: datetime | None
    dataset_id: str
    config: dict[str, Any]
    labels: dict[str, Any]
    owner: str
    links: dict[str, str]


class JobList(BaseModel):
    """One page of jobs, newest first."""

    items: list[JobDocument]
    total: int
    limit: int
    offset: int
    links: dict[str, str]


def job_document(request: Request, job: Job) -> JobDocument:
    """The API view of a job."""
    progress = job.progress_record

    def url(name: str) -> str:
        return str(request.url_for(name, job_id=job.id))

    links = {
        "self": url("get_job"),
        "events": url("job_events"),
        "cancel": url("cancel_job"),
        "dataset": str(request.url_for("get_dataset", dataset_id=job.dataset_id)),
    }
    if job.result_path:
        links["results"] = url("results_manifest")
        links["zarr"] = url("results_manifest") + "/zarr"
        links["zip"] = url("results_zip")
    return JobDocument(
        id=job.id,
        status=job.status,
        progress=progress.progress,
        stage=progress.stage,
        stages=[StageDocument.of(s) for s in progress.stages],
        message=progress.message,
        eta_s=progress.eta_s,
        error=None
        if job.error is None
        else JobErrorDocument(kind=job.error.kind, detail=job.error.detail),
        attempt=job.attempt,
        max_attempts=job.max_attempts,
        cancel_requested=job.cancel_requested,
        created=job.created,
        started=job.started,
        updated=job.updated,
        finished=job.finished,
        dataset_id=job.dataset_id,
        config=job.config,
        labels=job.labels,
        owner=job.owner,
        links=links,
    )


def _etag(body: bytes) -> str:
    return '"' + hashlib.sha256(body).hexdigest()[:32] + '"'


def _json_response(doc: BaseModel, status: int = 200, headers: dict[str, str] | None = None):
    body = doc.model_dump_json().encode()
    return Response(
        body,
        status_code=status,
        media_type="application/json",
        headers={"ETag": _etag(body), "Cache-Control": "no-cache", **(headers or {})},
    )


def _config_problem(exc: ConfigError) -> Problem:
    """A 422 at the field the error names (``ConfigError.field``), else at the config."""
    loc: list[str | int] = ["body", "config", *(exc.field.split(".") if exc.field else ())]
    return validation_problem([FieldError(loc=loc, msg=str(exc), type="config_error")])


_REPROBE_CPU_S = 30.0
"""CPU seconds of a re-probe (no value scan) when a job reads its dataset another way."""


def _data_problem(message: str, *field: str, kind: str = "dataset_error") -> Problem:
    loc: list[str | int] = ["body", "config", "data", *field]
    return validation_problem([FieldError(loc=loc, msg=message, type=kind)])


def _dataset_info(dataset: Dataset, data: DataConfig, settings: Settings) -> dict[str, Any]:
    """The probe of ``dataset`` read as ``data`` says: its stored info, or a new probe (in the
    bounded child, no value scan) when ``data`` differs from what it was probed with; a
    problem naming ``config.data`` when the file cannot be read that way. Blocks."""
    info = dataset.info or {}
    if info.get("data") == data.model_dump(mode="json"):
        return info
    entry = data_file(dataset.files)
    limits = probe_limits(
        int(entry.get("size") or 0),
        cpu_s=min(settings.probe_cpu_s or _REPROBE_CPU_S, _REPROBE_CPU_S),
        memory_bytes=settings.probe_memory_bytes,
        wall_s=settings.probe_wall_s,
    )
    outcome = run_probe(
        entry["path"], entry["name"], data, values=False, limits=limits, files=dataset.files
    )
    if outcome.info is None:
        raise _data_problem(outcome.reason or f"{entry['name']} cannot be read as config.data says")
    return outcome.info


def _check_job(
    config: ReconstructionConfig, info: dict[str, Any], dataset: Dataset, settings: Settings
) -> None:
    """Geometry and memory of ``config`` on the probed dataset; a 422 naming the field."""
    if info.get("scan_shape") is None:
        raise _data_problem(
            f"{data_file(dataset.files)['name']} is a stack of {info.get('n_frames')} frames "
            "without a scan shape: set data.scan_shape to (Ny, Nx) of the acquisition",
            "scan_shape",
            kind="missing",
        )
    scan_shape = tuple(info["scan_shape"])
    pattern_shape = tuple(info["pattern_shape"])
    limit = settings.max_job_memory_bytes or default_memory_limit_bytes()
    try:
        check_geometry(config, pattern_shape, scan_shape)
        if limit is not None:
            check_job_memory(
                config, scan_shape, pattern_shape, limit, load_bytes=info.get("load_bytes")
            )
    except ConfigError as exc:
        raise _config_problem(exc) from None


@router.post(
    "",
    status_code=201,
    response_model=JobDocument,
    summary="Submit a reconstruction job",
    responses={409: {"description": "the dataset is not ready"}},
)
async def create_job(
    body: JobCreate, request: Request, state: StateDep, user: CurrentUser
) -> Response:
    """Validate the config against the dataset (422 naming the field before any job exists)
    and queue the job; ``Location`` is its status URL."""
    dataset = await off_loop(state.store.get_dataset, body.dataset_id, owner=user)
    if dataset is None:
        raise Problem(404, f"there is no dataset {body.dataset_id!r}", slug="not-found")
    # A verifying dataset takes jobs: they wait for its value scan (JobStore.claim).
    if dataset.status not in (DatasetStatus.READY, DatasetStatus.VERIFYING):
        why = f" ({dataset.reason})" if dataset.reason else ""
        raise Problem(
            409,
            f"dataset {dataset.id} is {dataset.status}{why}; jobs need a ready dataset"
            + (
                ", wait until its upload is verified"
                if dataset.status in (DatasetStatus.UPLOADING, DatasetStatus.PROBING)
                else ""
            ),
            slug="dataset-not-ready",
        )
    config = body.config
    if "data" not in config.model_fields_set and "data" in dataset.metadata:
        config = config.model_copy(update={"data": data_config_of(dataset.metadata)})
    async with state.probe_slots:
        info = await off_loop(_dataset_info, dataset, config.data, state.settings)
    await off_loop(_check_job, config, info, dataset, state.settings)
    job = await off_loop(
        state.store.create_job, user, dataset.id, config.model_dump(mode="json"), body.labels
    )
    doc = job_document(request, job)
    return _json_response(doc, 201, {"Location": doc.links["self"]})


@router.get("", response_model=JobList, summary="List your jobs")
async def list_jobs(
    request: Request,
    state: StateDep,
    user: CurrentUser,
    status: JobStatus | None = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE_LIMIT)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_PAGE_OFFSET)] = 0,
) -> Response:
    """Newest first, ``limit`` per page; ``links.next`` and ``Link: rel="next"`` point at the
    next page while there is one."""
    jobs = await off_loop(
        state.store.list_jobs, owner=user, status=status, limit=limit, offset=offset
    )
    total = await off_loop(state.store.count_jobs, owner=user, status=status)
    links: dict[str, str] = {}
    if offset + len(jobs) < total:
        links["next"] = str(request.url.include_query_params(offset=offset + limit, limit=limit))
    if offset > 0:
        links["prev"] = str(
            request.url.include_query_params(offset=max(0, offset - limit), limit=limit)
        )
    page = JobList(
        items=[job_document(request, j) for j in jobs],
        total=total,
        limit=limit,
        offset=offset,
        links=links,
    )
    header = ", ".join(f'<{url}>; rel="{rel}"' for rel, url in links.items())
    return _json_response(page, headers={"Link": header} if header else None)


async def owned_job(state: ServiceState, job_id: str, user: str) -> Job:
    """The job, if it is ``user``'s; 404 otherwise (others' jobs do not exist for you)."""
    job = await off_loop(state.store.get_job, job_id, owner=user)
    if job is None:
        raise Problem(404, f"there is no job {job_id!r}", slug="not-found")
    return job


@router.get(
    "/{job_id}",
    response_model=JobDocument,
    summary="Status of a job",
    responses={304: {"description": "unchanged since the ETag in If-None-Match"}},
)
async def get_job(job_id: str, request: Request, state: StateDep, user: CurrentUser) -> Response:
    """The status document, with an ``ETag``; send it back in ``If-None-Match`` to get a
    bodiless 304 while nothing changed."""
    doc = job_document(request, await owned_job(state, job_id, user))
    response = _json_response(doc)
    tags = request.headers.get("if-none-match")
    if tags and (
        tags.strip() == "*"
        or response.headers["ETag"] in [t.strip().removeprefix("W/") for t in tags.split(",")]
    ):
        return Response(status_code=304, headers={"ETag": response.headers["ETag"]})
    return response


@router.post(
    "/{job_id}/cancel",
    status_code=202,
    response_model=JobDocument,
    summary="Cancel a job",
    responses={409: {"description": "the job already finished"}},
)
async def cancel_job(job_id: str, request: Request, state: StateDep, user: CurrentUser) -> Response:
    """A queued job is cancelled at once; a running one stops at its next iteration and keeps
    its partial results (watch its status turn ``cancelled``)."""
    await owned_job(state, job_id, user)
    job = await off_loop(state.store.request_cancel, job_id)
    return _json_response(job_document(request, job), 202)


@router.delete(
    "/{job_id}",
    status_code=204,
    summary="Delete a job and its results",
    responses={409: {"description": "the job is running; cancel it first"}},
)
async def delete_job(job_id: str, state: StateDep, user: CurrentUser) -> Response:
    """Removes the job record and its files (results, previews, checkpoints)."""
    job = await owned_job(state, job_id, user)
    await off_loop(state.store.delete_job, job.id)
    folder = state.layout.job_dir(job.id)
    await off_loop(shutil.rmtree, folder, ignore_errors=True)
    if job.result_path:
        await off_loop(_remove_result, Path(job.result_path), state.layout.jobs)
    return Response(status_code=204)


def _remove_result(result: Path, jobs: Path) -> None:
    """Remove a result store kept outside the job's folder, if it lies under `jobs`."""
    result = result.resolve()
    if jobs.resolve() in result.parents:
        shutil.rmtree(result, ignore_errors=True)


def _sse(event: str, data: Any, event_id: int | None = None) -> bytes:
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


@router.get(
    "/{job_id}/events",
    summary="Progress as Server-Sent Events",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"text/event-stream": {}},
            "description": "`progress` events (the status document), then `end`",
        }
    },
)
async def job_events(
    job_id: str, request: Request, state: StateDep, user: CurrentUser
) -> StreamingResponse:
    """One ``progress`` event (data: the status document) whenever the job's status or
    progress changes, then one ``end`` event once it is terminal."""
    await owned_job(state, job_id, user)
    settings = state.settings

    async def stream() -> AsyncIterator[bytes]:
        last: str | None = None
        sent_at = time.monotonic()
        n = 0
        while True:
            job = await off_loop(state.store.get_job, job_id, owner=user)
            if job is None:
                yield _sse("end", {"id": job_id, "status": "deleted"})
                return
            doc = job_document(request, job)
            key = doc.model_dump_json(exclude={"updated"})
            if key != last:
                n += 1
                yield _sse("progress", doc.model_dump(mode="json"), n)
                last, sent_at = key, time.monotonic()
            if job.status.terminal:
                yield _sse("end", {"id": job.id, "status": job.status.value})
                return
            if time.monotonic() - sent_at >= settings.events_keepalive_s:
                yield b": keep-alive\n\n"
                sent_at = time.monotonic()
            await asyncio.sleep(settings.events_poll_s)

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )
