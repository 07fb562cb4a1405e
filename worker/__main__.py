"""`python -m worker --db URL --storage DIR --slots N`: run a job supervisor until SIGTERM."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from worker.store import StoreError
from worker.supervisor import WorkerSettings, serve

__all__ = ["add_arguments", "main", "run_from_args"]

_DEFAULT_STORAGE = "icgd-data"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The worker's options (shared with `icgd worker`)."""
    defaults = WorkerSettings()
    parser.add_argument(
        "--storage",
        default=os.environ.get("ICGD_STORAGE_DIR", _DEFAULT_STORAGE),
        help="storage directory shared with the service (default: $ICGD_STORAGE_DIR or"
        f" ./{_DEFAULT_STORAGE})",
    )
    parser.add_argument(
        "--db",
        default=os.environ.get("ICGD_DATABASE_URL"),
        help="job store URL, sqlite:///abs/path.db or postgresql://... (default:"
        " $ICGD_DATABASE_URL or sqlite:///<storage>/icgd.db, as the service)",
    )
    parser.add_argument(
        "--slots",
        type=int,
        default=int(os.environ.get("ICGD_WORKER_SLOTS", "1")),
        help="jobs run at the same time, one process each (default: 1)",
    )
    parser.add_argument(
        "--lease-s",
        type=float,
        default=defaults.lease_s,
        help="seconds without heartbeat after which a job is taken back",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=defaults.checkpoint_every,
        help="iterations between checkpoints (0: only on shutdown)",
    )
    parser.add_argument(
        "--poll-s", type=float, default=defaults.poll_s, help="seconds between looks at the queue"
    )
    parser.add_argument(
        "--shutdown-grace-s",
        type=float,
        default=defaults.shutdown_grace_s,
        help="seconds the running jobs get to checkpoint on SIGTERM",
    )


def run_from_args(args: argparse.Namespace) -> int:
    """Start the supervisor from parsed `add_arguments` options; returns the exit code."""
    storage = Path(args.storage).resolve()
    url = args.db or f"sqlite:///{(storage / 'icgd.db').as_posix().lstrip('/')}"
    try:
        settings = WorkerSettings(
            lease_s=args.lease_s,
            checkpoint_every=args.checkpoint_every,
            poll_s=args.poll_s,
            shutdown_grace_s=args.shutdown_grace_s,
        )
        storage.mkdir(parents=True, exist_ok=True)
        return serve(url, storage, args.slots, settings)
    except ValueError as exc:
        print(f"icgd worker: {exc}", file=sys.stderr)
        return 2
    except StoreError as exc:
        print(f"icgd worker: {exc}", file=sys.stderr)
        return 1


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    parser = argparse.ArgumentParser(prog="python -m worker", description=__doc__)
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
