"""``icgd watch JOB``: follow a job to its end with per-stage progress bars."""

import argparse
import json
import sys

from icgd.cli._client_commands import connect, connection_parent, emit, format_status, guarded

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "watch",
        parents=[connection_parent()],
        help="follow a job until it ends (exit 1 if it failed or was cancelled)",
        description="Follow a job with one progress bar per stage. With --json, every status "
        "update is printed as one JSON line (NDJSON) instead.",
    )
    parser.add_argument("job", metavar="JOB", help="job id")
    parser.add_argument(
        "--timeout", type=float, default=None, metavar="S", help="give up after S seconds"
    )
    parser.set_defaults(run=_run)


def _print_line(document: dict) -> None:
    sys.stdout.write(json.dumps(document, sort_keys=True, default=str) + "\n")
    sys.stdout.flush()


@guarded
def _run(args: argparse.Namespace) -> int:
    with connect(args) as client:
        job = client.job(args.job)
        document = job.wait(
            progress=not (args.quiet or args.json),
            timeout=args.timeout,
            on_update=_print_line if args.json else None,
        )
    if not args.json:
        emit(args, document, format_status(document))
    return 0
