"""Dependencies shared by the routers: the job store, the storage layout, the current user.

The job store is synchronous (SQLite / psycopg); every call goes through :func:`off_loop` so
that the event loop never waits on the database or the disk.
"""

from collections.abc import Callable
from datetime import datetime
from functools import partial
from typing import Annotated, Any, TypeVar

import anyio.to_thread
from fastapi import Depends, Request

from service.layout import Layout
from service.problems import Problem
from service.settings import Settings, get_settings, is_loopback
from worker.store import JobStore, TokenStatus

__all__ = ["CurrentUser", "LayoutDep", "SettingsDep", "StoreDep", "current_user", "off_loop"]

_T = TypeVar("_T")


async def off_loop(fn: Callable[..., _T], /, *args: Any, **kwargs: Any) -> _T:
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
