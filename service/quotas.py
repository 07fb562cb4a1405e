"""The size limits of the server, checked against the sizes a new dataset declares before
any byte is stored: per file, per user and for the whole server."""

from service.deps import off_loop
from service.problems import Problem
from service.state import ServiceState

__all__ = ["check_quotas"]

_QUOTA_PAGE = 500


async def _declared_bytes(state: ServiceState, owner: str | None) -> int:
    """The sizes all datasets (of ``owner``, when given) declare, in bytes."""
    total = offset = 0
    while True:
        page = await off_loop(
            state.store.list_datasets, owner=owner, limit=_QUOTA_PAGE, offset=offset
        )
        total += sum(int(f.get("size") or 0) for d in page for f in d.files)
        offset += len(page)
        if len(page) < _QUOTA_PAGE:
            return total


async def check_quotas(state: ServiceState, user: str, sizes: list[tuple[str, str, int]]) -> None:
    """Refuse a new dataset whose files ``(field, name, size)`` break a size limit of the
    server: per file (413), per user (413) or for the whole server (507). Nothing is read."""
    settings = state.settings
    for field, name, size in sizes:
        if size > settings.max_upload_bytes:
            raise Problem(
                413,
                f"{field}: {name!r} has {size} bytes; this server accepts at most "
                f"{settings.max_upload_bytes} bytes per file (setting ICGD_MAX_UPLOAD_BYTES)",
                slug="too-large",
            )
    need = sum(size for _, _, size in sizes)
    used = await _declared_bytes(state, user)
    if used + need > settings.max_user_bytes:
        raise Problem(
            413,
            f"your datasets hold {used} bytes and this one needs {need}, more than the "
            f"{settings.max_user_bytes} bytes each user may store (setting "
            "ICGD_MAX_USER_BYTES); delete datasets you no longer need",
            slug="user-quota-exceeded",
        )
    used = await _declared_bytes(state, None)
    if used + need > settings.max_storage_bytes:
        raise Problem(
            507,
            f"the server's datasets hold {used} bytes and this one needs {need}, more than the "
            f"{settings.max_storage_bytes} bytes it may store (setting ICGD_MAX_STORAGE_BYTES); "
            "try again once space is freed",
            slug="insufficient-storage",
        )
