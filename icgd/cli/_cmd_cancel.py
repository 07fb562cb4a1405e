"""``icgd cancel JOB``: ask the worker to stop a job (partial results are kept)."""

import argparse

from icgd.cli._client_commands import connect, connection_parent, emit, guarded

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "cancel", parents=[connection_parent()], help="cancel a queued or running job"
    )
    parser.add_argument("job", metavar="JOB", help="job id")
    parser.set_defaults(run=_run)


@guarded
def _run(args: argparse.Namespace) -> int:
    with connect(args) as client:
        document = client.job(args.job).cancel()
    emit(args, document, f"job {args.job}: {document.get('status', '?')}"
         + (" (cancel requested)" if document.get("status") not in
            ("cancelled", "succeeded", "failed") else ""))
    return 0
