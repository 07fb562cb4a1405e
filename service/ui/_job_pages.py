"""The job list, the job page, and what the live page reads (with the session cookie).

Stage titles come from each job's progress record (the workflow's, written by the worker);
the pages keep no table of their own.
"""

import json
from importlib import resources
from typing import Annotated, Any
from urllib.parse import urlencode

from fastapi import APIRouter, Query, Request
from fastapi.responses import (
    FileResponse,
    HTMLResponse,
    Response,
    StreamingResponse,
)

from service.deps import (
    LayoutDep,
    PageUserDep,
    SettingsDep,
    StoreDep,
    off_loop,
)
from service.jobs import job_document, job_events, owned_job
from service.problems import Problem
from service.results import results_preview, results_report, results_zip
from service.state import StateDep
from service.ui._common import (
    _duration,
    _esc,
    _here,
    _Html,
    _iso,
    _job_id_ok,
    _message,
    _page,
    _render,
    _sign_in_needed,
    _user,
    _when,
)
from worker.store import Job, JobStatus, ProgressRecord, StageProgress
from worker.store.layout import PREVIEW_NAMES

__all__ = ["router"]

router = APIRouter(include_in_schema=False)

_STATIC = {"ui.css": "text/css; charset=utf-8", "jobs.js": "text/javascript; charset=utf-8"}
_PREVIEW_ALT = {
    "phase": "Phase of the reconstructed object",
    "amplitude": "Amplitude of the reconstructed object",
    "probe": "Reconstructed probe",
    "positions": "Scan positions and their corrections",
    "error": "Error metric against iteration",
}

_PAGE_SIZE = 50


def _fraction(job: Job) -> float:
    return 1.0 if job.status is JobStatus.SUCCEEDED else job.progress_record.progress


def _percent(fraction: float) -> str:
    return f"{100 * fraction:.0f} %"


def _title(stage: StageProgress) -> str:
    """A stage's title from the progress record, capitalised for a heading."""
    return stage.label[:1].upper() + stage.label[1:]


def _current_title(record: ProgressRecord) -> str:
    if record.stage is None:
        return "—"
    return _title(record.current() or StageProgress(record.stage))


def _mode(job: Job) -> str:
    return str(job.config.get("mode", "icgd"))


def _labels(job: Job) -> _Html:
    if not job.labels:
        return _Html("")
    items = " ".join(
        f'<span class="label">{_esc(k)}={_esc(v)}</span>' for k, v in sorted(job.labels.items())
    )
    return _Html(f" {items}")


def _row(job: Job) -> str:
    fraction = _fraction(job)
    return _render(
        "job_row.html",
        id=job.id,
        short_id=job.id[:12],
        labels=_labels(job),
        status=job.status.value,
        progress=f"{fraction:.4f}",
        percent=_percent(fraction),
        stage=_current_title(job.progress_record),
        mode=_mode(job),
        created=_when(job.created),
        created_iso=_iso(job.created),
    )


def _number(value: Any, fmt: str) -> str:
    try:
        return format(float(value), fmt)
    except (TypeError, ValueError):
        return "—"


def _stage_rows(job: Job) -> str:
    stages = job.progress_record.stages
    if not stages:
        return '<tr class="empty"><td colspan="5">No stage has started yet.</td></tr>'
    rows = []
    for stage in stages:
        total = stage.iterations_total
        rows.append(
            _render(
                "stage_row.html",
                name=stage.name,
                title=_title(stage),
                status=stage.status.value,
                iteration=min(stage.iteration, total),
                total=max(total, 1),
                error=_number(stage.metrics.error, ".4g"),
                rms=_number(stage.metrics.position_update_rms_A, ".3g"),
            )
        )
    return "\n".join(rows)


def _previews(job: Job, present: set[str]) -> str:
    figures = []
    version = int(job.updated.timestamp()) if job.updated else 0
    for name in PREVIEW_NAMES:
        figures.append(
            _render(
                "preview.html",
                name=name,
                src=f"/ui/jobs/{job.id}/previews/{name}.png?v={version}",
                alt=_PREVIEW_ALT.get(name, name),
                caption=name,
                hidden=_Html("" if name in present else "hidden"),
            )
        )
    return "\n".join(figures)


def _error_text(job: Job) -> str:
    if job.error is None:
        return ""
    kind = getattr(job.error.kind, "value", job.error.kind)
    return f"{kind}: {job.error.detail}"


@router.get("/jobs", response_class=HTMLResponse)
async def jobs_page(
    request: Request,
    store: StoreDep,
    settings: SettingsDep,
    status: Annotated[JobStatus | None, Query(description="only jobs with this status")] = None,
    page: Annotated[int, Query(ge=1, le=10**6, description="page number, 50 jobs a page")] = 1,
) -> HTMLResponse:
    """The user's jobs, newest first."""
    who = await _user(request, store, settings)
    if isinstance(who, Problem):
        return _sign_in_needed(who, _here(request), settings)
    user = who.user
    offset = (page - 1) * _PAGE_SIZE
    jobs = await off_loop(store.list_jobs, user, status, _PAGE_SIZE, offset)
    total = await off_loop(store.count_jobs, user, status)
    rows = "\n".join(_row(job) for job in jobs) or (
        '<tr class="empty"><td colspan="6">No jobs yet. Submit one with '
        "<code>icgd submit FILE --config CFG</code>.</td></tr>"
    )
    all_current = ' aria-current="page"' if status is None else ""
    filters = [f'<a href="/ui/jobs"{all_current}>all</a>']
    for choice in JobStatus:
        current = ' aria-current="page"' if status is choice else ""
        filters.append(f'<a href="/ui/jobs?status={choice.value}"{current}>{choice.value}</a>')
    shown = f"{offset + 1}–{offset + len(jobs)} of {total}" if jobs else f"0 of {total}"
    caption = f"Jobs of {user}" + (f" with status {status.value}" if status else "") + f": {shown}"
    pager = []
    query = {"status": status.value} if status else {}
    if page > 1:
        pager.append(
            f'<a rel="prev" href="/ui/jobs?{urlencode({**query, "page": page - 1})}">← newer</a>'
        )
    if offset + len(jobs) < total:
        pager.append(
            f'<a rel="next" href="/ui/jobs?{urlencode({**query, "page": page + 1})}">older →</a>'
        )
    content = _render(
        "jobs.html",
        filters=_Html(" · ".join(filters)),
        caption=caption,
        rows=_Html(rows),
        pager=_Html(
            f'<nav class="pager" aria-label="pages">{" ".join(pager)}</nav>' if pager else ""
        ),
    )
    return _page("Jobs", "jobs", content, who)


@router.get("/jobs/{job_id}", response_class=HTMLResponse)
async def job_page(
    job_id: str, request: Request, store: StoreDep, settings: SettingsDep, layout: LayoutDep
) -> HTMLResponse:
    """One job: status, per-stage progress, previews, links to the results."""
    who = await _user(request, store, settings)
    if isinstance(who, Problem):
        return _sign_in_needed(who, _here(request), settings)
    if not _job_id_ok(job_id):
        return _message(404, "No such job", f"{job_id!r} is not a job id.", who)
    job = await off_loop(store.get_job, job_id, who.user)
    if job is None:
        return _message(404, "No such job", f"There is no job {job_id} of yours.", who)
    present = await off_loop(
        lambda: {n for n in PREVIEW_NAMES if layout.preview_file(job.id, n).is_file()}
    )
    fraction = _fraction(job)
    record = job.progress_record
    eta_text = (
        f"about {_duration(record.eta_s)} left"
        if record.eta_s is not None and job.status is JobStatus.RUNNING
        else ""
    )
    error = _error_text(job)
    cancellable = not job.status.terminal
    content = _render(
        "job.html",
        id=job.id,
        status=job.status.value,
        stage=_current_title(record),
        eta=eta_text,
        progress=f"{fraction:.4f}",
        percent=_percent(fraction),
        message=record.message or "",
        error=error,
        error_hidden=_Html("" if error else "hidden"),
        stages=_Html(_stage_rows(job)),
        cancel=_Html(_render("cancel_form.html", id=job.id, csrf=who.csrf) if cancellable else ""),
        preview_names=",".join(PREVIEW_NAMES),
        previews=_Html(_previews(job, present)),
        base_url=str(request.base_url).rstrip("/"),
        dataset_id=job.dataset_id,
        mode=_mode(job),
        attempt=f"{job.attempt} of {job.max_attempts}",
        created=_when(job.created),
        started=_when(job.started),
        finished=_when(job.finished),
        config=json.dumps(job.config, indent=2, sort_keys=True),
    )
    return _page(f"Job {job.id[:12]}", "job", content, who)


@router.get("/static/{name}")
async def static_file(name: str) -> Response:
    """The stylesheet and the script of the pages."""
    media = _STATIC.get(name)
    if media is None:
        return Response("not found", status_code=404, media_type="text/plain")
    body = resources.files("service.ui").joinpath("static", name).read_bytes()
    return Response(body, media_type=media, headers={"Cache-Control": "no-cache"})


@router.get("/jobs/{job_id}/status")
async def job_status(job_id: str, request: Request, state: StateDep, who: PageUserDep) -> Response:
    """The job's status document (as ``GET /v1/jobs/{id}``), for the pages' script."""
    doc = job_document(request, await owned_job(state, job_id, who.user))
    return Response(
        doc.model_dump_json(), media_type="application/json", headers={"Cache-Control": "no-store"}
    )


@router.get("/jobs/{job_id}/events", response_class=StreamingResponse)
async def job_page_events(
    job_id: str, request: Request, state: StateDep, who: PageUserDep
) -> StreamingResponse:
    """The job's progress as Server-Sent Events (as ``GET /v1/jobs/{id}/events``)."""
    return await job_events(job_id, request, state, who.user)


@router.get("/jobs/{job_id}/previews/{name}.png", response_class=FileResponse)
async def job_page_preview(
    job_id: str, name: str, state: StateDep, who: PageUserDep
) -> FileResponse:
    """A preview image of the job (as ``GET /v1/jobs/{id}/previews/{name}.png``)."""
    return await results_preview(job_id, name, state, who.user)


@router.get("/jobs/{job_id}/report", response_class=FileResponse)
async def job_page_report(job_id: str, state: StateDep, who: PageUserDep) -> FileResponse:
    """The job's report (as ``GET /v1/jobs/{id}/report``)."""
    return await results_report(job_id, state, who.user)


@router.get("/jobs/{job_id}/results.zip", response_class=StreamingResponse)
async def job_page_zip(job_id: str, state: StateDep, who: PageUserDep) -> StreamingResponse:
    """The job's results as one zip (as ``GET /v1/jobs/{id}/results.zip``)."""
    return await results_zip(job_id, state, who.user)
