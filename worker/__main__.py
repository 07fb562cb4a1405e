"""`python -m worker --db URL --storage DIR --slots N`: run a job supervisor until SIGTERM."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from worker.store import StoreError
from worker.supervisor import WorkerSettings, serve, verify_settings
from worker.verify import VerifySettings

__all__ = ["add_arguments", "main", "run_from_args", "settings_from_args"]

_DEFAULT_STORAGE = "icgd-data"

_SCAN_LIMITS: tuple[tuple[str, type, str, str, str], ...] = (
    ("--scan-cpu-s", float, "ICGD_PROBE_CPU_S", "CPU seconds the value scan of one upload may use",
     "30 s + 20 s per GiB of its files"),
    ("--scan-memory-bytes", int, "ICGD_PROBE_MEMORY_BYTES",
     "address space of the value scan's process", "2 GiB"),
    ("--scan-wall-s", float, "ICGD_PROBE_WALL_S",
     "wall-clock seconds before a value scan is stopped", "twice its CPU time + 60 s"),
)
"""The value scan's limits: option, type, the service's variable it defaults to, meaning, and
the default without it."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The worker's options (shared with `icgd worker`). The value scan's limits default to the
    variables the service reads for its own probe, so one setting bounds both."""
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
    for option, kind, variable, meaning, fallback in _SCAN_LIMITS:
        parser.add_argument(
            option,
            type=kind,
            default=os.environ.get(variable) or None,
            help=f"{meaning} (default: ${variable}, or {fallback})",
        )


def settings_from_args(args: argparse.Namespace) -> tuple[WorkerSettings, VerifySettings]:
    """The supervisor's and the value scan's settings from parsed `add_arguments` options;
    raises ValueError naming a bad one."""
    settings = WorkerSettings(
        lease_s=args.lease_s,
        checkpoint_every=args.checkpoint_every,
        poll_s=args.poll_s,
        shutdown_grace_s=args.shutdown_grace_s,
    )
    for name in ("scan_cpu_s", "scan_memory_bytes", "scan_wall_s"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {value}")
    verify = verify_settings(
        settings, cpu_s=args.scan_cpu_s, memory_bytes=args.scan_memory_bytes,
        wall_s=args.scan_wall_s,
    )
    return settings, verify


def run_from_args(args: argparse.Namespace) -> int:
    """Start the supervisor from parsed `add_arguments` options; returns the exit code."""
    storage = Path(args.storage).resolve()
    url = args.db or f"sqlite:///{(storage / 'icgd.db').as_posix().lstrip('/')}"
    try:
        settings, verify = settings_from_args(args)
        storage.mkdir(parents=True, exist_ok=True)
        return serve(url, storage, args.slots, settings, verify)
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
