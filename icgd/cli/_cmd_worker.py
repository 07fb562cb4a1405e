"""``icgd worker --db URL --storage DIR --slots N``: run reconstruction jobs on this host.

Needs the worker extra (``pip install 'icgd[worker]'``); the numerical core is imported only
by the job processes the worker starts.
"""

import argparse

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "worker",
        help="run the job worker (claims jobs from the job store until SIGTERM)",
        description="Run queued reconstruction jobs, each in its own process.",
    )
    from worker.__main__ import add_arguments

    add_arguments(parser)
    parser.set_defaults(run=_run)


def _run(args: argparse.Namespace) -> int:
    import logging

    from worker.__main__ import run_from_args

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    return run_from_args(args)
