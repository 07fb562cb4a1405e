"""Dependencies shared by the routers: the job store, the storage layout, the current user.

The job store is synchronous (SQLite / psycopg); every call goes through :func:`off_loop` so
that the event loop never waits on the database or the disk.
"""

from collections.abc import Callable
from functools import partial
from typing import Annotated, Any, TypeVar

import anyio.to_thread
from fastapi import Depends, Request

from service.layout import Layout
from service.problems import Problem
from service.settings import Settings, get_settings, is_loopback
from worker.store import JobStore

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


async def current_user(request: Request, store: StoreDep, settings: SettingsDep) -> str:
    """The user a request acts for: the owner of its bearer token, or the open-mode user.

    Open mode (no token sent) is granted only while the store holds no token at all, the
    settings allow it, the server is bound to loopback and the client is on loopback.
    """
    auth = request.headers.get("authorization")
    if auth is not None:
        scheme, _, token = auth.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise _unauthorized(
                f"the Authorization header must be 'Bearer <token>'; {_HOW_TO_AUTH}"
            )
        user = await off_loop(store.user_for_token, token.strip())
        if user is None:
            raise _unauthorized(f"the bearer token is not known; {_HOW_TO_AUTH}")
        return user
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
