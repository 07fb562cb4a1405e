"""The job pages: server-rendered HTML from the job store, kept live by a small script.

``/ui/jobs`` lists the user's jobs; ``/ui/jobs/{id}`` shows one job's per-stage progress, its
preview images and links to the results. The pages are complete without JavaScript; with it,
``jobs.js`` follows ``/ui/jobs/{id}/events`` (EventSource, falling back to polling
``/ui/jobs/{id}/status``) and updates the page in place. Templates are plain
``string.Template`` files and every interpolated value is HTML-escaped here.

Who the pages act for (:func:`service.deps.page_user`): a bearer header, else the session
cookie that ``/ui/login`` gives for an API token (see :mod:`service.sessions`), else open
mode. The pages read a job through ``/ui/jobs/{id}/…`` routes that take the cookie; the JSON
API under ``/v1`` takes bearer tokens only. Every POST (sign-in, sign-out, cancel) must come
from the pages' own origin, and those of a browser (cookie or open mode) carry the CSRF token
of its session in a hidden field; anything else is refused with 403.
"""

import contextlib
import html
import json
import time
from collections.abc import AsyncIterator
from datetime import datetime
from functools import cache
from importlib import resources
from string import Template
from typing import Annotated, Any
from urllib.parse import parse_qsl, urlencode, urlsplit

from fastapi import APIRouter, Query, Request
from fastapi.responses import (
    FileResponse,
    HTMLResponse,
    RedirectResponse,
    Response,
    StreamingResponse,
)

from service.deps import (
    LayoutDep,
    PageUser,
    PageUserDep,
    SettingsDep,
    StoreDep,
    off_loop,
    open_session_keeper,
    page_user,
    session_keeper,
)
from service.jobs import job_document, job_events, owned_job
from service.layout import PREVIEW_NAMES
from service.problems import Problem
from service.results import results_preview, results_report, results_zip
from service.sessions import COOKIE, COOKIE_PATH, same_origin
from service.state import StateDep
from worker.store import IllegalTransition, Job, JobStatus, TokenStatus

__all__ = ["router"]


@contextlib.asynccontextmanager
async def _lifespan(app: Any) -> AsyncIterator[None]:
    """Read the session key (generated at the first start) before the first request."""
    await off_loop(open_session_keeper, app)
    yield


router = APIRouter(prefix="/ui", include_in_schema=False, lifespan=_lifespan)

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
_MAX_FORM_BYTES = 16384
_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "same-origin",
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self'; object-src 'none'; base-uri 'none'; "
        "form-action 'self'; frame-ancestors 'none'"
    ),
}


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


def _account(who: PageUser | None) -> str:
    """The header's right-hand side: who is signed in, and the sign-out button."""
    if who is None:
        return '<a class="account" href="/ui/login">Sign in</a>'
    if who.via == "session":
        return _render("account.html", user=who.user, csrf=who.csrf)
    how = "open mode" if who.via == "open" else "bearer token"
    return f'<span class="account"><strong>{_esc(who.user)}</strong> ({how})</span>'


def _page(
    title: str, page: str, content: str, who: PageUser | None, status_code: int = 200
) -> HTMLResponse:
    account = "" if page == "login" and who is None else _account(who)  # the form is here
    body = _render(
        "base.html", title=title, page=page, content=_Html(content), account=_Html(account)
    )
    return HTMLResponse(body, status_code=status_code, headers=dict(_HEADERS))


def _message(
    status_code: int, title: str, detail: str, who: PageUser | None = None
) -> HTMLResponse:
    content = _render("message.html", title=title, detail=detail)
    return _page(title, "message", content, who, status_code)


def _login_form(next_path: str, lifetime_s: float) -> str:
    return _render("login_form.html", next=next_path, lifetime=_duration(lifetime_s))


def _sign_in_needed(problem: Problem, next_path: str, settings: Any) -> HTMLResponse:
    """401: why the request was refused, and the sign-in form (back to ``next_path``)."""
    content = _render(
        "signin_needed.html",
        detail=problem.detail,
        form=_Html(_login_form(next_path, settings.ui_session_s)),
    )
    response = _page("Sign-in needed", "login", content, None, problem.status)
    if problem.headers:
        response.headers.update(problem.headers)
    return response


async def _user(request: Request, store: StoreDep, settings: SettingsDep) -> PageUser | Problem:
    try:
        return await page_user(request, store, settings)
    except Problem as problem:
        return problem


def _here(request: Request) -> str:
    query = request.url.query
    return request.url.path + (f"?{query}" if query else "")


def _safe_next(value: str | None) -> str:
    """A page of this site to go to after signing in (never another site, nor the sign-in
    routes themselves); the job list otherwise."""
    default = "/ui/jobs"
    if not value or len(value) > 1024 or any(c in value for c in "\\\r\n\t"):
        return default
    try:
        parts = urlsplit(value)
    except ValueError:
        return default
    if parts.scheme or parts.netloc or not (parts.path == "/ui" or parts.path.startswith("/ui/")):
        return default
    if parts.path.startswith(("/ui/login", "/ui/logout", "/ui/static")):
        return default
    return value


async def _form(request: Request) -> dict[str, str]:
    """The fields of a small ``application/x-www-form-urlencoded`` body (empty otherwise)."""
    media = request.headers.get("content-type", "").partition(";")[0].strip().lower()
    if media != "application/x-www-form-urlencoded":
        return {}
    body = b""
    async for chunk in request.stream():
        body += chunk
        if len(body) > _MAX_FORM_BYTES:
            return {}
    try:
        pairs = parse_qsl(body.decode("utf-8"), keep_blank_values=True, max_num_fields=16)
    except (UnicodeDecodeError, ValueError):
        return {}
    return dict(pairs)


def _forbidden(detail: str, who: PageUser | None = None) -> HTMLResponse:
    return _message(403, "Request refused", detail, who)


_CROSS_SITE = (
    "This form was not sent from this server's own pages (its Origin or Referer names "
    "another site, or none), so it was refused. Use the buttons on the job pages."
)
_STALE_FORM = (
    "The form's security token does not match your session (the page is older than your "
    "sign-in, or the form was not sent from this server's pages). Reload the page and try again."
)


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


def _job_id_ok(job_id: str) -> bool:
    return len(job_id) <= 128 and job_id.replace("-", "").replace("_", "").isalnum()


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


# -- what the live page reads (with the session cookie: the /v1 API takes bearer tokens only) --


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


# -- the forms: cancel, sign in, sign out ------------------------------------------------------


def _see_other(url: str) -> RedirectResponse:
    return RedirectResponse(url, status_code=303, headers={"Cache-Control": "no-store"})


async def _browser_form_ok(request: Request, who: PageUser) -> tuple[bool, str]:
    """Whether a form POST of a browser (cookie or open mode) is same-origin and carries the
    CSRF token of its session; bearer requests need neither (no browser sends that header by
    itself). The second value says why not."""
    if who.via == "bearer":
        return True, ""
    if not same_origin(request.headers):
        return False, _CROSS_SITE
    keeper = await session_keeper(request)
    form = await _form(request)
    if not keeper.csrf_ok(who.csrf_subject, form.get("csrf")):
        return False, _STALE_FORM
    return True, ""


@router.post("/jobs/{job_id}/cancel", response_class=HTMLResponse)
async def cancel_from_page(
    job_id: str, request: Request, store: StoreDep, settings: SettingsDep
) -> Response:
    """The job page's cancel button: then back to the job page (303)."""
    who = await _user(request, store, settings)
    if isinstance(who, Problem):
        return _sign_in_needed(who, f"/ui/jobs/{job_id}" if _job_id_ok(job_id) else "", settings)
    ok, why = await _browser_form_ok(request, who)
    if not ok:
        return _forbidden(why, who)
    job = await off_loop(store.get_job, job_id, who.user) if _job_id_ok(job_id) else None
    if job is None:
        return _message(404, "No such job", f"There is no job {job_id} of yours.", who)
    try:
        await off_loop(store.request_cancel, job.id)
    except IllegalTransition:
        return _message(
            409,
            "Already finished",
            f"Job {job.id} already {job.status.value}: nothing to cancel.",
            who,
        )
    return _see_other(f"/ui/jobs/{job.id}")


def _set_cookie(response: Response, request: Request, value: str, max_age: int) -> None:
    response.set_cookie(
        COOKIE,
        value,
        max_age=max_age,
        path=COOKIE_PATH,
        secure=request.url.scheme == "https",
        httponly=True,
        samesite="strict",
    )


def _clear_cookie(response: Response, request: Request) -> None:
    _set_cookie(response, request, "", 0)


def _login_page(
    request: Request,
    settings: Any,
    next_path: str,
    notice: str = "",
    status_code: int = 200,
    who: PageUser | None = None,
) -> HTMLResponse:
    content = _render(
        "login.html",
        notice=_Html(f'<p class="notice" role="alert">{_esc(notice)}</p>' if notice else ""),
        form=_Html(_login_form(next_path, settings.ui_session_s)),
    )
    return _page("Sign in", "login", content, who, status_code)


@router.get("/login", response_class=HTMLResponse)
async def login_page(
    request: Request,
    store: StoreDep,
    settings: SettingsDep,
    next_page: Annotated[str | None, Query(alias="next", max_length=1024)] = None,
    signed_out: Annotated[bool, Query()] = False,
) -> Response:
    """The sign-in form: an API token for a session cookie of the job pages."""
    target = _safe_next(next_page)
    who = await _user(request, store, settings)
    if isinstance(who, PageUser) and who.via == "session":
        return _see_other(target)
    if isinstance(who, PageUser) and who.via == "open":
        return _message(
            200,
            "No sign-in needed",
            "This server runs in open mode (loopback, no API token exists): the job pages "
            "work without signing in.",
            who,
        )
    notice = "You are signed out." if signed_out else ""
    if isinstance(who, Problem) and "sign-in to the job pages ended" in who.detail:
        notice = who.detail
    response = _login_page(request, settings, target, notice)
    if request.cookies.get(COOKIE) and isinstance(who, Problem):
        _clear_cookie(response, request)  # a cookie that no longer works
    return response


@router.post("/login", response_class=HTMLResponse)
async def login(request: Request, store: StoreDep, settings: SettingsDep) -> Response:
    """Check the token of the form; a live one gets a session cookie and a redirect (303)."""
    if not same_origin(request.headers):
        return _forbidden(_CROSS_SITE)
    form = await _form(request)
    target = _safe_next(form.get("next"))
    token = form.get("token", "").strip()
    if not token:
        return _login_page(request, settings, target, "Enter an API token.", 400)
    info = await off_loop(store.authenticate, token)
    if info is None:
        notice = "That token is not known: check that you copied all of it."
    elif info.status is TokenStatus.REVOKED:
        notice = f"The token {info.id} was revoked on {_when(info.revoked)} UTC; ask for a new one."
    elif info.status is TokenStatus.EXPIRED:
        notice = f"The token {info.id} expired on {_when(info.expires)} UTC; ask for a new one."
    else:
        notice = ""
    if info is None or notice:
        return _login_page(request, settings, target, notice, 401)
    keeper = await session_keeper(request)
    value, session = keeper.issue(info.user, info.id, settings.ui_session_s, info.expires)
    response = _see_other(target)
    _set_cookie(response, request, value, max(1, session.expires - int(time.time())))
    return response


@router.post("/logout", response_class=HTMLResponse)
async def logout(request: Request, store: StoreDep, settings: SettingsDep) -> Response:
    """End this browser's session for good (a copy of its cookie stops working too)."""
    if not same_origin(request.headers):
        return _forbidden(_CROSS_SITE)
    who = await _user(request, store, settings)
    if isinstance(who, PageUser) and who.session is not None:
        ok, why = await _browser_form_ok(request, who)
        if not ok:
            return _forbidden(why, who)
        keeper = await session_keeper(request)
        await off_loop(keeper.end, who.session)
    response = _see_other("/ui/login?signed_out=true")
    _clear_cookie(response, request)
    return response
