"""``icgd openapi [--out FILE]``: write the service's OpenAPI document (JSON)."""

import argparse
import sys
from pathlib import Path

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser("openapi", help="write the service's OpenAPI document")
    parser.add_argument(
        "--out",
        type=Path,
        metavar="FILE",
        help="where to write it (e.g. openapi/openapi.json); default: stdout",
    )
    parser.set_defaults(run=_run)


def _run(args: argparse.Namespace) -> int:
    from service.app import openapi_json

    text = openapi_json()
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, encoding="utf-8")
        print(f"wrote {args.out}", file=sys.stderr)
    return 0
