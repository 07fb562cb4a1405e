"""``icgd download JOB DEST``: download a job's results as a zip archive."""

import argparse

from icgd.cli._client_commands import connect, connection_parent, emit, guarded

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "download",
        parents=[connection_parent()],
        help="download a job's results.zip",
        description="Download the results (zarr store in a zip) to DEST, a file name or an "
        "existing folder (then DEST/<job id>.zip). Written atomically.",
    )
    parser.add_argument("job", metavar="JOB", help="job id")
    parser.add_argument("dest", metavar="DEST", help="target file or folder")
    parser.set_defaults(run=_run)


@guarded
def _run(args: argparse.Namespace) -> int:
    with connect(args) as client:
        path = client.job(args.job).download(args.dest)
    emit(args, {"job": args.job, "path": str(path), "bytes": path.stat().st_size}, str(path))
    return 0
