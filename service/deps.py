"""Dependencies shared by the routers: the job store, the storage layout, the current user.

The job store is synchronous (SQLite / psycopg); every call goes through :func:`off_loop` so
that the event loop never waits on the database or the disk.
"""

import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from functools import partial
from typing import Annotated, Any, Literal, ParamSpec, TypeVar

import anyio.to_thread
from fastapi import Depends, Request

from service.problems import Problem
from service.sessions import COOKIE, ENDED_FILE, KEY_FILE, Session, SessionKeeper
from service.settings import Settings, get_settings, is_loopback
from worker.store import JobStore, TokenInfo, TokenStatus
from worker.store.layout import Layout

__all__ = [
    "CurrentUser",
    "LayoutDep",
    "PageUser",
    "PageUserDep",
    "SettingsDep",
    "StoreDep",
    "current_user",
    "off_loop",
    "open_session_keeper",
    "page_user",
    "session_keeper",
]

_T = TypeVar("_T")
_P = ParamSpec("_P")


async def off_loop(fn: Callable[_P, _T], /, *args: _P.args, **kwargs: _P.kwargs) -> _T:
    """Run a blocking call (database, disk, hashing) in a worker thread."""
    return await anyio.to_thread.run_sync(partial(fn, *args, **kwargs))


async def get_store(request: Request) -> JobStore:
    """The app's job store (opened by the lifespan)."""
    return request.app.state.service.store


async def get_layout(request: Request) -> Layout:
    """The app's storage layout."""
    return request.app.state.service.layout


StoreDep = Annotated[JobStore, Depends(get_store)]
LayoutDep = Annotated[Layout, Depends(get_layout)]
SettingsDep = Annotated[Settings, Depends(get_settings)]

_HOW_TO_AUTH = (
    "send 'Authorization: Bearer <token>'; an administrator creates tokens with "
    "'icgd token create --user NAME'"
)
_NEW_TOKEN = (
    "ask an administrator for a new one ('icgd token create --user NAME [--expires-in DAYS]') "
    "and send it as 'Authorization: Bearer <token>'"
)


def _when(moment: datetime | None) -> str:
    return "an unknown date" if moment is None else f"{moment:%Y-%m-%d %H:%M} UTC"


async def current_user(request: Request, store: StoreDep, settings: SettingsDep) -> str:
    """The user a request acts for: the owner of its bearer token, or the open-mode user.

    Open mode (no token sent) is granted only while the store holds no token at all (revoked
    and expired ones count: a server that had tokens never falls back to open mode), the
    settings allow it, the server is bound to loopback and the client is on loopback. Revoked
    and expired tokens are refused at once (401, saying why); the store records each token's
    last use at most about once a minute.
    """
    auth = request.headers.get("authorization")
    if auth is not None:
        scheme, _, token = auth.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise _unauthorized(
                f"the Authorization header must be 'Bearer <token>'; {_HOW_TO_AUTH}"
            )
        info = await off_loop(store.authenticate, token.strip())
        if info is None:
            raise _unauthorized(f"the bearer token is not known; {_HOW_TO_AUTH}")
        if info.status is TokenStatus.REVOKED:
            raise _unauthorized(
                f"the bearer token {info.id} was revoked on {_when(info.revoked)}; {_NEW_TOKEN}"
            )
        if info.status is TokenStatus.EXPIRED:
            raise _unauthorized(
                f"the bearer token {info.id} expired on {_when(info.expires)}; {_NEW_TOKEN}"
            )
        return info.user
    client = request.client.host if request.client else ""
    if (
        settings.open_mode
        and is_loopback(settings.host)
        and is_loopback(client)
        and await off_loop(store.count_tokens) == 0
    ):
        return settings.open_user
    raise _unauthorized(f"this request needs a bearer token; {_HOW_TO_AUTH}")


def _unauthorized(detail: str) -> Problem:
    return Problem(
        401, detail, slug="unauthorized", headers={"WWW-Authenticate": 'Bearer realm="icgd"'}
    )


CurrentUser = Annotated[str, Depends(current_user)]


# -- browser sessions of the job pages (/ui only; the JSON API above takes bearer tokens) ------


@dataclass(frozen=True)
class PageUser:
    """Who a job page acts for, and how they were recognised.

    ``via``: ``bearer`` (an Authorization header, exactly as the API checks it), ``session``
    (a session cookie from ``/ui/login`` whose token is still live) or ``open`` (open mode).
    ``csrf`` is the token the page's forms carry back.
    """

    user: str
    via: Literal["bearer", "session", "open"]
    session: Session | None
    csrf: str

    @property
    def csrf_subject(self) -> str:
        return csrf_subject(self.user, self.session)


def csrf_subject(user: str, session: Session | None) -> str:
    """What a form's CSRF token is bound to: the session's nonce, or the user."""
    return f"session:{session.nonce}" if session else f"user:{user}"


_KEEPER_LOCK = threading.Lock()


def open_session_keeper(app: Any) -> SessionKeeper:
    """The session keeper of ``app`` (its key read, or generated at the first start, from the
    storage folder or ``ui_session_key_file``); the pages' router opens it at start-up. Blocks."""
    with _KEEPER_LOCK:
        keeper = getattr(app.state, "ui_sessions", None)
        if keeper is None:
            settings: Settings = app.state.settings
            storage = settings.storage_dir.resolve()
            keeper = SessionKeeper(
                settings.ui_session_key_file or storage / KEY_FILE, storage / ENDED_FILE
            )
            app.state.ui_sessions = keeper
        return keeper


async def session_keeper(request: Request) -> SessionKeeper:
    """The app's session keeper."""
    keeper = getattr(request.app.state, "ui_sessions", None)
    return keeper if keeper is not None else await off_loop(open_session_keeper, request.app)


def _live_token(store: JobStore, user: str, token_id: str) -> TokenInfo | None:
    return next((t for t in store.list_tokens(user) if t.id == token_id), None)


async def check_session(store: JobStore, session: Session) -> str | None:
    """Why a signed session no longer authenticates (its token was revoked, expired or is
    gone), or None while its token is live: checked on every request."""
    info = await off_loop(_live_token, store, session.user, session.token_id)
    if info is None or info.user != session.user:
        return f"the API token {session.token_id} it was made from no longer exists"
    if info.status is TokenStatus.REVOKED:
        return f"the API token {info.id} it was made from was revoked on {_when(info.revoked)}"
    if info.status is TokenStatus.EXPIRED:
        return f"the API token {info.id} it was made from expired on {_when(info.expires)}"
    return None


async def page_user(request: Request, store: StoreDep, settings: SettingsDep) -> PageUser:
    """The user a job page acts for: a bearer header (checked by :func:`current_user`), else
    a live session cookie, else open mode; 401 otherwise (saying why a session ended).

    Only the pages under ``/ui`` use this: a cookie never authenticates the JSON API.
    """
    keeper = await session_keeper(request)
    if request.headers.get("authorization") is not None:
        user = await current_user(request, store, settings)
        return PageUser(user, "bearer", None, keeper.csrf(csrf_subject(user, None)))
    ended = None
    value = request.cookies.get(COOKIE)
    if value:
        session, ended = await off_loop(keeper.read, value)
        if session is not None:
            ended = await check_session(store, session)
            if ended is None:
                subject = csrf_subject(session.user, session)
                return PageUser(session.user, "session", session, keeper.csrf(subject))
    try:
        user = await current_user(request, store, settings)
    except Problem:
        if ended:
            raise _unauthorized(
                f"your sign-in to the job pages ended: {ended}. Sign in again at /ui/login "
                "with a live API token"
            ) from None
        raise
    return PageUser(user, "open", None, keeper.csrf(csrf_subject(user, None)))


PageUserDep = Annotated[PageUser, Depends(page_user)]
