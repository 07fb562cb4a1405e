"""What the client commands of the CLI share: connection options, output, exit codes.

Exit codes follow :mod:`icgd.cli`: 0 success, 1 the job or operation failed, 2 bad input (a
config or file the server or the client rejects), 3 another server error, 4 no server.
"""

import argparse
import functools
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from icgd.cli import EXIT_FAILED, EXIT_SERVER, EXIT_UNREACHABLE, EXIT_USAGE
from icgd.client._client import Client
from icgd.client._http import DEFAULT_URL
from icgd.client.errors import (
    ApiError,
    DatasetInvalid,
    IcgdError,
    JobFailed,
    ServerUnreachable,
    ValidationFailed,
)

__all__ = ["connect", "connection_parent", "emit", "existing_files", "format_status", "guarded"]



def connection_parent() -> argparse.ArgumentParser:
    """A parent parser with ``--url``, ``--token``, ``--json`` and ``--quiet``."""
    parent = argparse.ArgumentParser(add_help=False)
    group = parent.add_argument_group("server")
    group.add_argument(
        "--url", help=f"server URL (default: $ICGD_URL, else {DEFAULT_URL})", default=None
    )
    group.add_argument("--token", help="API token (default: $ICGD_TOKEN)", default=None)
    out = parent.add_argument_group("output")
    out.add_argument("--json", action="store_true", help="print JSON on stdout, for scripts")
    out.add_argument("-q", "--quiet", action="store_true", help="no progress bars on stderr")
    return parent


def connect(args: argparse.Namespace) -> Client:
    """The client the command's options ask for."""
    return Client(args.url, args.token)


def emit(args: argparse.Namespace, document: Any, text: str) -> None:
    """Print ``document`` as JSON with ``--json``, else the human-readable ``text``."""
    if args.json:
        sys.stdout.write(json.dumps(document, indent=2, sort_keys=True, default=str) + "\n")
    elif text:
        sys.stdout.write(text.rstrip("\n") + "\n")
    sys.stdout.flush()


def existing_files(paths: list[str]) -> list[Path]:
    """The paths as files; a ValueError (exit 2) names the first one that is not a file."""
    out = []
    for raw in paths:
        path = Path(raw).expanduser()
        if not path.is_file():
            what = "a directory" if path.is_dir() else "not found"
            raise ValueError(f"{raw}: {what}; give the path of a dataset file")
        out.append(path)
    return out


def guarded(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Turn the client's exceptions into a one-paragraph message and the documented code."""

    @functools.wraps(run)
    def wrapper(args: argparse.Namespace) -> int:
        try:
            return run(args)
        except JobFailed as exc:
            if getattr(args, "json", False):
                emit(args, exc.document, "")
            print(f"icgd: {exc}", file=sys.stderr)
            return EXIT_FAILED
        except (ValidationFailed, DatasetInvalid) as exc:
            print(f"icgd: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        except ApiError as exc:
            print(f"icgd: error: server answered {exc}", file=sys.stderr)
            return EXIT_SERVER
        except ServerUnreachable as exc:
            print(f"icgd: error: {exc}", file=sys.stderr)
            return EXIT_UNREACHABLE
        except (IcgdError, TimeoutError) as exc:
            print(f"icgd: error: {exc}", file=sys.stderr)
            return EXIT_FAILED
        except ValueError as exc:
            print(f"icgd: error: {exc}", file=sys.stderr)
            return EXIT_USAGE

    return wrapper


def format_status(document: dict[str, Any]) -> str:
    """A few readable lines for one job's status document."""
    progress = float(document.get("progress") or 0.0)
    lines = [
        f"job {document.get('id')}  {document.get('status')}  {100 * progress:5.1f} %"
        + (f"  stage {document['stage']}" if document.get("stage") else "")
    ]
    for stage in document.get("stages") or ():
        total = stage.get("iterations_total") or 0
        metrics = stage.get("metrics") or {}
        error = metrics.get("error") if isinstance(metrics, dict) else None
        lines.append(
            f"  {stage.get('name', '?'):<12} {stage.get('status', '?'):<9} "
            f"{str(stage.get('iteration', 0)) + '/' + str(total):<11}"
            + (f"  error {float(error):.4g}" if error is not None else "")
        )
    error = document.get("error")
    if isinstance(error, dict) and error.get("detail"):
        lines.append(f"  error ({error.get('kind', '?')}): {error['detail']}")
    elif document.get("message"):
        lines.append(f"  {document['message']}")
    return "\n".join(lines)
