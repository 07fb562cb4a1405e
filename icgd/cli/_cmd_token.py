"""``icgd token create --user NAME``: create an API token (printed once, stored hashed)."""

import argparse
import os
import sys
from pathlib import Path

__all__ = ["register"]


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
        "--db",
        metavar="URL",
        default=os.environ.get("ICGD_DATABASE_URL"),
        help="job store URL, sqlite:///... or postgresql://... (default: $ICGD_DATABASE_URL)",
    )
    create.add_argument(
        "--storage",
        metavar="DIR",
        type=Path,
        default=os.environ.get("ICGD_STORAGE_DIR"),
        help="storage folder of 'icgd serve', for its SQLite file (default: $ICGD_STORAGE_DIR)",
    )
    create.set_defaults(run=_create)


def _create(args: argparse.Namespace) -> int:
    from icgd.cli import EXIT_USAGE
    from icgd.cli._cmd_serve import store_url_for
    from worker.store import StoreError, open_store

    user = args.user.strip()
    if not user or any(c.isspace() for c in user):
        print(f"--user: {args.user!r} must be a non-empty name without spaces", file=sys.stderr)
        return EXIT_USAGE
    if not args.db and not args.storage:
        print("icgd token create: give --db URL or --storage DIR", file=sys.stderr)
        return EXIT_USAGE
    url = store_url_for(args.storage, args.db)
    try:
        with open_store(url) as store:
            token = store.create_token(user)
    except (StoreError, ValueError) as exc:
        print(f"icgd token create: {exc}", file=sys.stderr)
        return EXIT_USAGE
    sys.stdout.write(token + "\n")
    print(f"token for {user!r} created; it is shown only this once", file=sys.stderr)
    return 0
