"""The job pages: server-rendered HTML from the job store, kept live by a small script.

``/ui/jobs`` lists the user's jobs; ``/ui/jobs/{id}`` shows one job's per-stage progress, its
preview images and links to the results. The pages are complete without JavaScript; with it,
``jobs.js`` follows ``/v1/jobs/{id}/events`` (EventSource, falling back to polling the status
document) and updates the page in place. Templates are plain ``string.Template`` files and
every interpolated value is HTML-escaped here.
"""

import html
import json
from datetime import datetime
from functools import cache
from importlib import resources
from string import Template
from typing import Annotated, Any
from urllib.parse import urlencode

from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from service.deps import LayoutDep, SettingsDep, StoreDep, current_user, off_loop
from service.layout import PREVIEW_NAMES
from service.problems import Problem
from worker.store import Job, JobStatus

__all__ = ["router"]

router = APIRouter(prefix="/ui", include_in_schema=False)

_STATIC = {"ui.css": "text/css; charset=utf-8", "jobs.js": "text/javascript; charset=utf-8"}
_STAGE_TITLES = {
    "calibration": "Geometric calibration",
    "stage1": "Stage 1 · ePIE, positions fixed",
    "stage2": "Stage 2 · constrained GD",
    "stage3": "Stage 3 · plain GD for HPF",
    "stage4": "Stage 4 · refinement",
}
_PREVIEW_ALT = {
    "phase": "Phase of the reconstructed object",
    "amplitude": "Amplitude of the reconstructed object",
    "probe": "Reconstructed probe",
    "positions": "Scan positions and their corrections",
    "error": "Error metric against iteration",
}
_PAGE_SIZE = 50


@cache
def _template(file_name: str) -> Template:
    text = resources.files("service.ui").joinpath("templates", file_name).read_text("utf-8")
    return Template(text)


def _render(template: str, /, **values: Any) -> str:
    return _template(template).substitute({k: _esc(v) for k, v in values.items()})


def _esc(value: Any) -> str:
    if isinstance(value, _Html):
        return value.text
    return html.escape("" if value is None else str(value), quote=True)


class _Html:
    """Already-rendered markup, interpolated without escaping."""

    def __init__(self, text: str):
        self.text = text


def _page(title: str, page: str, content: str, status_code: int = 200) -> HTMLResponse:
    body = _render("base.html", title=title, page=page, content=_Html(content))
    headers = {"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff"}
    return HTMLResponse(body, status_code=status_code, headers=headers)


def _message(status_code: int, title: str, detail: str) -> HTMLResponse:
    return _page(title, "message", _render("message.html", title=title, detail=detail), status_code)


async def _user(request: Request, store: StoreDep, settings: SettingsDep) -> str | Problem:
    try:
        return await current_user(request, store, settings)
    except Problem as problem:
        return problem


def _when(value: datetime | None) -> str:
    return value.strftime("%Y-%m-%d %H:%M:%S") if value else "—"


def _iso(value: datetime | None) -> str:
    return value.isoformat() if value else ""


def _fraction(job: Job) -> float:
    if job.status is JobStatus.SUCCEEDED:
        return 1.0
    try:
        return min(1.0, max(0.0, float(job.progress.get("progress") or 0.0)))
    except (TypeError, ValueError):
        return 0.0


def _percent(fraction: float) -> str:
    return f"{100 * fraction:.0f} %"


def _stage_title(name: str | None, mode: str | None = None) -> str:
    """The stage's name for people; stages 2 and 3 of the comparison modes say what ran."""
    if not name:
        return "—"
    if name in ("stage2", "stage3") and mode in ("gd", "none"):
        return f"Stage {name[-1]} · {'plain GD' if mode == 'gd' else 'ePIE, positions fixed'}"
    return _STAGE_TITLES.get(name, name)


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
        stage=_stage_title(job.progress.get("stage"), _mode(job)),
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
    stages = [s for s in job.progress.get("stages") or () if isinstance(s, dict)]
    if not stages:
        return '<tr class="empty"><td colspan="5">No stage has started yet.</td></tr>'
    rows = []
    for stage in stages:
        name = str(stage.get("name", "?"))
        metrics = stage.get("metrics") if isinstance(stage.get("metrics"), dict) else {}
        total = max(int(stage.get("iterations_total") or 0), 0)
        iteration = min(int(stage.get("iteration") or 0), total) if total else 0
        rows.append(
            _render(
                "stage_row.html",
                name=name,
                title=_stage_title(name, _mode(job)),
                status=str(stage.get("status", "pending")),
                iteration=iteration,
                total=max(total, 1),
                error=_number(metrics.get("error"), ".4g"),
                rms=_number(metrics.get("position_update_rms_A"), ".3g"),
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
                src=f"/v1/jobs/{job.id}/previews/{name}.png?v={version}",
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


@router.get("", response_class=RedirectResponse)
async def ui_root() -> RedirectResponse:
    """The pages start at the job list."""
    return RedirectResponse("/ui/jobs", status_code=307)


@router.get("/jobs", response_class=HTMLResponse)
async def jobs_page(
    request: Request,
    store: StoreDep,
    settings: SettingsDep,
    status: Annotated[JobStatus | None, Query(description="only jobs with this status")] = None,
    page: Annotated[int, Query(ge=1, le=10**6, description="page number, 50 jobs a page")] = 1,
) -> HTMLResponse:
    """The user's jobs, newest first."""
    user = await _user(request, store, settings)
    if isinstance(user, Problem):
        return _message(user.status, "Sign-in needed", user.detail)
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
    return _page("Jobs", "jobs", content)


@router.get("/jobs/{job_id}", response_class=HTMLResponse)
async def job_page(
    job_id: str, request: Request, store: StoreDep, settings: SettingsDep, layout: LayoutDep
) -> HTMLResponse:
    """One job: status, per-stage progress, previews, links to the results."""
    user = await _user(request, store, settings)
    if isinstance(user, Problem):
        return _message(user.status, "Sign-in needed", user.detail)
    if len(job_id) > 128 or not job_id.replace("-", "").replace("_", "").isalnum():
        return _message(404, "No such job", f"{job_id!r} is not a job id.")
    job = await off_loop(store.get_job, job_id, user)
    if job is None:
        return _message(404, "No such job", f"There is no job {job_id} of yours.")
    previews_dir = layout.previews_dir(job.id)
    present = await off_loop(
        lambda: {n for n in PREVIEW_NAMES if (previews_dir / f"{n}.png").is_file()}
    )
    fraction = _fraction(job)
    eta = job.progress.get("eta_s")
    eta_text = (
        f"about {_duration(float(eta))} left"
        if isinstance(eta, int | float) and job.status is JobStatus.RUNNING
        else ""
    )
    error = _error_text(job)
    cancellable = not job.status.terminal
    content = _render(
        "job.html",
        id=job.id,
        status=job.status.value,
        stage=_stage_title(job.progress.get("stage"), _mode(job)),
        eta=eta_text,
        progress=f"{fraction:.4f}",
        percent=_percent(fraction),
        message=str(job.progress.get("message") or ""),
        error=error,
        error_hidden=_Html("" if error else "hidden"),
        stages=_Html(_stage_rows(job)),
        cancel=_Html(
            '<button type="button" data-action="cancel">Cancel job</button>' if cancellable else ""
        ),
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
    return _page(f"Job {job.id[:12]}", "job", content)


def _duration(seconds: float) -> str:
    seconds = max(0.0, seconds)
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


@router.get("/static/{name}")
async def static_file(name: str) -> Response:
    """The stylesheet and the script of the pages."""
    media = _STATIC.get(name)
    if media is None:
        return Response("not found", status_code=404, media_type="text/plain")
    body = resources.files("service.ui").joinpath("static", name).read_bytes()
    return Response(body, media_type=media, headers={"Cache-Control": "no-cache"})
