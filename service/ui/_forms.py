"""The forms of the pages: cancel, sign in, sign out (same-origin, CSRF-checked)."""

import time
from typing import Annotated, Any
from urllib.parse import parse_qsl, urlsplit

from fastapi import APIRouter, Query, Request
from fastapi.responses import (
    HTMLResponse,
    RedirectResponse,
    Response,
)

from service.deps import (
    PageUser,
    SettingsDep,
    StoreDep,
    off_loop,
    session_keeper,
)
from service.problems import Problem
from service.sessions import COOKIE, COOKIE_PATH, same_origin
from service.ui._common import (
    _CROSS_SITE,
    _STALE_FORM,
    _esc,
    _forbidden,
    _Html,
    _job_id_ok,
    _login_form,
    _message,
    _page,
    _render,
    _sign_in_needed,
    _user,
    _when,
)
from worker.store import IllegalTransition, TokenStatus

__all__ = ["router"]

router = APIRouter(include_in_schema=False)

_MAX_FORM_BYTES = 16384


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
