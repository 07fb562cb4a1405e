"""``icgd upload FILE...``: upload files as one dataset (resumable) and print its id."""

import argparse
import json

from icgd.cli._client_commands import connect, connection_parent, emit, existing_files, guarded

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "upload",
        parents=[connection_parent()],
        help="upload dataset files (resumable); prints the dataset id",
        description="Upload one or more files as one dataset. An interrupted upload resumes "
        "where it stopped when the same command runs again.",
    )
    parser.add_argument("files", nargs="+", metavar="FILE", help="dataset file(s)")
    parser.add_argument("--name", help="dataset name (default: the first file's stem)")
    parser.add_argument(
        "--metadata", type=_json_object, default=None, metavar="JSON",
        help="free-form metadata as a JSON object, e.g. '{\"sample\": \"MoS2\"}'",
    )
    parser.set_defaults(run=_run)


def _json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not valid JSON: {exc}") from exc
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError("must be a JSON object ({...})")
    return value


@guarded
def _run(args: argparse.Namespace) -> int:
    files = existing_files(args.files)
    with connect(args) as client:
        dataset = client.upload(
            files, metadata=args.metadata, name=args.name, progress=not (args.quiet or args.json)
        )
    emit(args, {"id": dataset.id, "name": dataset.name, "status": dataset.status,
                "info": dataset.info}, dataset.id)
    return 0
