"""What every page shares: templates with every value HTML-escaped, the page frame and its
security headers, messages, who the request acts for, and small formatters."""

import html
from datetime import datetime
from functools import cache
from importlib import resources
from string import Template
from typing import Any

from fastapi import Request
from fastapi.responses import (
    HTMLResponse,
)

from service.deps import (
    PageUser,
    SettingsDep,
    StoreDep,
    page_user,
)
from service.problems import Problem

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


def _job_id_ok(job_id: str) -> bool:
    return len(job_id) <= 128 and job_id.replace("-", "").replace("_", "").isalnum()


def _duration(seconds: float) -> str:
    seconds = max(0.0, seconds)
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
