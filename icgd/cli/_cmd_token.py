"""``icgd token create|list|revoke``: the server's API tokens, straight in its job store.

A token is printed once by ``create`` and stored only as its sha256; ``list`` shows each
token's id, user, times and status (never the token or its hash); ``revoke ID`` refuses the
token from the next request on.
"""

import argparse
import math
import os
import sys
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:  # imported where used, so that the client's other commands start light
    from worker.store import JobStore, TokenInfo

__all__ = ["register"]

_T = TypeVar("_T")

_DAY_S = 86400.0


def _store_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--db",
        metavar="URL",
        default=os.environ.get("ICGD_DATABASE_URL"),
        help="job store URL, sqlite:///... or postgresql://... (default: $ICGD_DATABASE_URL)",
    )
    parser.add_argument(
        "--storage",
        metavar="DIR",
        type=Path,
        default=os.environ.get("ICGD_STORAGE_DIR"),
        help="storage folder of 'icgd serve', for its SQLite file (default: $ICGD_STORAGE_DIR)",
    )


def register(subparsers) -> None:
    parser = subparsers.add_parser("token", help="manage the server's API tokens")
    sub = parser.add_subparsers(dest="token_command", required=True, metavar="WHAT")
    create = sub.add_parser(
        "create",
        help="create a token for a user and print it (once)",
        description="Create a bearer token for USER in the server's job store and print it on "
        "stdout. Only its sha256 is stored: keep the printed token, it cannot be shown again.",
    )
    create.add_argument("--user", required=True, help="the user the token acts for")
    create.add_argument(
        "--expires-in",
        metavar="DAYS",
        type=float,
        default=None,
        help="the token stops working after DAYS days (a decimal number; default: never)",
    )
    _store_options(create)
    create.set_defaults(run=_create)
    listing = sub.add_parser(
        "list",
        help="list the tokens: id, user, created, expires, last used, status",
        description="List the tokens of the server's job store (never the tokens themselves). "
        "Last use is recorded at most about once a minute per token.",
    )
    listing.add_argument("--user", default=None, help="only the tokens of this user")
    _store_options(listing)
    listing.set_defaults(run=_list)
    revoke = sub.add_parser(
        "revoke",
        help="revoke a token: the next request with it is refused",
        description="Revoke the token with this ID (from 'icgd token list'). It is refused "
        "from the next request on; the record stays, so the server never falls back to open "
        "mode.",
    )
    revoke.add_argument("id", metavar="ID", help="the token's id, as 'icgd token list' shows")
    _store_options(revoke)
    revoke.set_defaults(run=_revoke)


def _in_store(
    args: argparse.Namespace,
    command: str,
    work: "Callable[[JobStore], _T]",
    errors: tuple[type[Exception], ...],
) -> _T | None:
    """``work(store)`` inside the job store the arguments name; None (a usage error) once a
    message on stderr says why it could not run: no store named, or ``errors`` raised."""
    from icgd.cli._cmd_serve import store_url_for
    from worker.store import StoreError, open_store

    if not args.db and not args.storage:
        print(f"icgd token {command}: give --db URL or --storage DIR", file=sys.stderr)
        return None
    try:
        store = open_store(store_url_for(args.storage, args.db))
    except (StoreError, ValueError) as exc:
        print(f"icgd token {command}: {exc}", file=sys.stderr)
        return None
    try:
        with store:
            return work(store)
    except errors as exc:
        print(f"icgd token {command}: {exc}", file=sys.stderr)
        return None


def _when(moment: datetime | None, never: str = "never") -> str:
    return never if moment is None else f"{moment:%Y-%m-%dT%H:%M}Z"


def _create(args: argparse.Namespace) -> int:
    from icgd.cli import EXIT_USAGE
    from worker.store import StoreError

    user = args.user.strip()
    if not user or any(c.isspace() for c in user):
        print(f"--user: {args.user!r} must be a non-empty name without spaces", file=sys.stderr)
        return EXIT_USAGE
    days = args.expires_in
    if days is not None and not (math.isfinite(days) and days > 0):
        print(f"--expires-in: {days!r} must be a positive number of days", file=sys.stderr)
        return EXIT_USAGE

    def create(store: "JobStore") -> "tuple[str, TokenInfo]":
        token = store.create_token(user, None if days is None else days * _DAY_S)
        return token, next(t for t in store.list_tokens(user) if t.id == store.token_id(token))

    created = _in_store(args, "create", create, (StoreError, ValueError))
    if created is None:
        return EXIT_USAGE
    token, info = created
    sys.stdout.write(token + "\n")
    expiry = f"expires {_when(info.expires)}" if info.expires else "never expires"
    print(
        f"token {info.id} for {user!r} created ({expiry}); it is shown only this once",
        file=sys.stderr,
    )
    return 0


def _list(args: argparse.Namespace) -> int:
    from icgd.cli import EXIT_USAGE
    from worker.store import StoreError, TokenStatus

    tokens = _in_store(args, "list", lambda store: store.list_tokens(args.user), (StoreError,))
    if tokens is None:
        return EXIT_USAGE
    rows = [("ID", "USER", "CREATED", "EXPIRES", "LAST USED", "STATUS")]
    for t in tokens:
        status = t.status.value
        if t.status is TokenStatus.REVOKED:
            status += f" {_when(t.revoked)}"
        rows.append((t.id, t.user, _when(t.created), _when(t.expires), _when(t.last_used), status))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip())
    if not tokens:
        print("no tokens" + (f" of {args.user!r}" if args.user else ""), file=sys.stderr)
    return 0


def _revoke(args: argparse.Namespace) -> int:
    from icgd.cli import EXIT_USAGE
    from worker.store import StoreError

    def revoke(store: "JobStore") -> "tuple[TokenInfo | None, TokenInfo]":
        before = {t.id: t for t in store.list_tokens()}.get(args.id.strip())
        return before, store.revoke_token(args.id.strip())

    # NotFound is a StoreError: its message names the fix
    revoked = _in_store(args, "revoke", revoke, (StoreError, ValueError))
    if revoked is None:
        return EXIT_USAGE
    before, info = revoked
    if before is not None and before.revoked is not None:
        print(f"token {info.id} of {info.user!r} was already revoked on {_when(info.revoked)}")
    else:
        print(f"token {info.id} of {info.user!r} revoked; requests with it are now refused")
    return 0
