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

This module joins the pages' routes under ``/ui``: the job list, the job page and what its
script reads (:mod:`service.ui._job_pages`), and the forms (:mod:`service.ui._forms`), over
the shared templates and page frame (:mod:`service.ui._common`).
"""

import contextlib
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter
from fastapi.responses import RedirectResponse

from service.deps import off_loop, open_session_keeper
from service.ui import _forms, _job_pages

__all__ = ["router"]


@contextlib.asynccontextmanager
async def _lifespan(app: Any) -> AsyncIterator[None]:
    """Read the session key (generated at the first start) before the first request."""
    await off_loop(open_session_keeper, app)
    yield


router = APIRouter(prefix="/ui", include_in_schema=False, lifespan=_lifespan)


@router.get("", response_class=RedirectResponse)
async def ui_root() -> RedirectResponse:
    """The pages start at the job list."""
    return RedirectResponse("/ui/jobs", status_code=307)


router.include_router(_job_pages.router)
router.include_router(_forms.router)
