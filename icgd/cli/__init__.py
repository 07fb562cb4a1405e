"""The ``icgd`` command line: one module per command group, each with ``register(subparsers)``.

Heavy dependencies (the numerical core, the server) are imported inside the commands that need
them, so the client commands start fast and install light.

Exit codes: 0 success; 1 the job or operation failed; 2 usage or input error (bad config, bad
file); 3 the server answered with an error; 4 could not reach the server; 130 interrupted.
"""

import argparse
import importlib
import sys

__all__ = ["EXIT_FAILED", "EXIT_OK", "EXIT_SERVER", "EXIT_UNREACHABLE", "EXIT_USAGE", "main"]

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_SERVER = 3
EXIT_UNREACHABLE = 4
EXIT_INTERRUPTED = 130

_COMMAND_MODULES = (
    "config",
    "simulate",
    "reconstruct",
    "worker",
    "serve",
    "token",
    "openapi",
    "upload",
    "submit",
    "status",
    "watch",
    "cancel",
    "download",
    "analyze",
    "demo",
    "inspect",
)


def _parser() -> argparse.ArgumentParser:
    from importlib.metadata import version

    parser = argparse.ArgumentParser(
        prog="icgd",
        description="Scan-position correction for electron ptychography (iCGD).",
        epilog=__doc__.split("\n\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"icgd {version('icgd')}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(f"icgd.cli._cmd_{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        return int(args.run(args) or EXIT_OK)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
