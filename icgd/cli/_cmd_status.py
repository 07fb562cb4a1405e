"""``icgd status [JOB]``: one job's status, or the list of your jobs."""

import argparse

from icgd.cli._client_commands import connect, connection_parent, emit, format_status, guarded

__all__ = ["register"]

_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "status", parents=[connection_parent()], help="show a job's status, or list jobs"
    )
    parser.add_argument("job", nargs="?", metavar="JOB", help="job id (default: list jobs)")
    parser.add_argument("--status", choices=_STATUSES, help="list only jobs with this status")
    parser.add_argument("--limit", type=int, default=50, help="list at most this many jobs")
    parser.set_defaults(run=_run)


@guarded
def _run(args: argparse.Namespace) -> int:
    with connect(args) as client:
        if args.job:
            document = client.job(args.job).status()
            emit(args, document, format_status(document))
            return 0
        jobs = client.jobs(status=args.status, limit=args.limit)
    documents = [job.last_status or {"id": job.id} for job in jobs]
    rows = [
        f"{d.get('id')}  {d.get('status', '?'):<9} {100 * float(d.get('progress') or 0):5.1f} %"
        f"  {d.get('stage') or '-':<11} {d.get('created', '')}"
        for d in documents
    ]
    emit(args, documents, "\n".join(rows) if rows else "no jobs")
    return 0
