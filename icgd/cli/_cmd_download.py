"""``icgd download JOB DEST [--report]``: download a job's results as a zip archive, or only
its report."""

import argparse

from icgd.cli._client_commands import connect, connection_parent, emit, guarded

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "download",
        parents=[connection_parent()],
        help="download a job's results.zip (or, with --report, only its report.html)",
        description="Download the results (zarr store, previews and report.html in one zip) to "
        "DEST, a file name or an existing folder (then DEST/<job id>.zip). With --report, "
        "download only the job's report instead of the zip: one self-contained HTML page "
        "(config, calibration, timings, plots, precision analysis) to open in a browser, "
        "small where the zip can be large; DEST is then the .html file, or an existing folder "
        "(then DEST/<job id>.report.html). The zip holds the same page as report.html. "
        "Written atomically.",
    )
    parser.add_argument("job", metavar="JOB", help="job id")
    parser.add_argument("dest", metavar="DEST", help="target file or folder")
    parser.add_argument(
        "--report",
        action="store_true",
        help="save only report.html (instead of the zip, which contains it too)",
    )
    parser.set_defaults(run=_run)


@guarded
def _run(args: argparse.Namespace) -> int:
    with connect(args) as client:
        job = client.job(args.job)
        path = job.save_report(args.dest) if args.report else job.download(args.dest)
    document = {
        "job": args.job,
        "path": str(path),
        "bytes": path.stat().st_size,
        "kind": "report" if args.report else "zip",
    }
    emit(args, document, str(path))
    return 0
