"""``icgd submit FILE... --config CFG``: upload (or reuse a dataset) and queue a job."""

import argparse

from icgd.cli._client_commands import (
    connect,
    connection_parent,
    emit,
    existing_files,
    format_status,
    guarded,
)

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "submit",
        parents=[connection_parent()],
        help="upload a dataset and queue a reconstruction; prints the job id",
        description="Upload FILE(s) (or use --dataset) and queue a reconstruction with the "
        "config (JSON or TOML; `icgd config example` prints one).",
    )
    parser.add_argument("files", nargs="*", metavar="FILE", help="dataset file(s) to upload")
    parser.add_argument("--dataset", metavar="ID", help="an uploaded dataset instead of FILE")
    parser.add_argument("--config", required=True, metavar="CFG", help="config file (.json/.toml)")
    parser.add_argument("--name", help="dataset name when uploading")
    parser.add_argument(
        "--label", action="append", default=[], metavar="KEY=VALUE", type=_label,
        help="a label on the job (repeatable)",
    )
    parser.add_argument("--wait", action="store_true", help="wait for the job, showing progress")
    parser.add_argument("--timeout", type=float, default=None, metavar="S", help="with --wait")
    parser.set_defaults(run=_run)


def _label(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r}: give a label as KEY=VALUE")
    return key, value


@guarded
def _run(args: argparse.Namespace) -> int:
    if bool(args.files) == bool(args.dataset):
        raise ValueError("give either dataset FILE(s) or --dataset ID (not both, not neither)")
    from icgd.client import load_config

    config = load_config(args.config)  # a bad config file exits 2 before any upload
    progress = not (args.quiet or args.json)
    with connect(args) as client:
        if args.files:
            dataset = client.upload(existing_files(args.files), name=args.name, progress=progress)
        else:
            dataset = client.dataset(args.dataset)
        job = client.submit(dataset, config, labels=dict(args.label))
        if not args.wait:
            emit(args, job.last_status or {"id": job.id}, job.id)
            return 0
        if not args.json:
            print(job.id, flush=True)
        document = job.wait(progress=progress, timeout=args.timeout)
    emit(args, document, format_status(document))
    return 0
