"""``icgd serve --storage DIR``: the embedded default, the API server and a worker supervisor
on one SQLite file and one storage folder, stopped together by Ctrl-C or SIGTERM."""

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

__all__ = ["register", "store_url_for"]

_DB_NAME = "icgd.db"


def store_url_for(storage: Path | None, db: str | None) -> str:
    """The job store URL: ``db`` if given, else the SQLite file inside ``storage``."""
    if db:
        return db
    if storage is None:
        raise ValueError("give --db URL or --storage DIR")
    path = (Path(storage).expanduser().resolve() / _DB_NAME).as_posix()
    return "sqlite:///" + path.lstrip("/")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="run the API server and the workers (the embedded default)",
        description="Serve the HTTP API and run reconstruction jobs in worker processes, on one "
        "job store (a SQLite file in DIR unless --db is given) and one storage folder. Bound to "
        "loopback with no API token, the server is open to local users; bound elsewhere it "
        "needs tokens ('icgd token create').",
    )
    parser.add_argument(
        "--storage",
        required=True,
        type=Path,
        metavar="DIR",
        help="folder for uploads, datasets, results (created if missing)",
    )
    parser.add_argument("--db", metavar="URL", help=f"job store URL (default: DIR/{_DB_NAME})")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="N",
        help="jobs run at once, each in its own process (default 1; 0 = none)",
    )
    parser.add_argument(
        "--log-level", default="info", choices=("critical", "error", "warning", "info", "debug")
    )
    parser.set_defaults(run=_run)


def _run(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from icgd.cli import EXIT_FAILED, EXIT_USAGE
    from service.app import OpenModeRefused, check_open_mode, create_app
    from service.problems import RequestIdLogFilter
    from service.settings import Settings
    from worker.store import StoreError, open_store

    if args.workers < 0:
        print("--workers: must be ≥ 0", file=sys.stderr)
        return EXIT_USAGE
    storage = args.storage.expanduser().resolve()
    try:
        storage.mkdir(parents=True, exist_ok=True)
        settings = Settings(
            storage_dir=storage,
            database_url=store_url_for(storage, args.db),
            host=args.host,
            port=args.port,
        )
        with open_store(settings.store_url) as store:
            check_open_mode(settings, store.count_tokens())
    except (OSError, StoreError, ValidationError, OpenModeRefused) as exc:
        print(f"icgd serve: {exc}", file=sys.stderr)
        return EXIT_USAGE

    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s [%(request_id)s] %(message)s"
    )
    for handler in logging.getLogger().handlers:  # every record, in a request or not
        handler.addFilter(RequestIdLogFilter())
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    supervisor = supervisor_thread = None
    server = uvicorn.Server(
        uvicorn.Config(
            create_app(settings),
            host=args.host,
            port=args.port,
            log_level=args.log_level,
            timeout_graceful_shutdown=10,
        )
    )
    server_thread = threading.Thread(target=server.run, name="icgd-http", daemon=True)
    try:
        if args.workers:
            from worker.supervisor import Supervisor
            from worker.verify import VerifySettings

            # The same probe limits bound the workers' value scans of uploads.
            verify = VerifySettings(
                cpu_s=settings.probe_cpu_s,
                memory_bytes=settings.probe_memory_bytes,
                wall_s=settings.probe_wall_s,
            )
            supervisor = Supervisor(
                settings.store_url, str(storage), slots=args.workers, verify=verify
            )
            supervisor_thread = threading.Thread(
                target=supervisor.run, name="icgd-supervisor", daemon=True
            )
            supervisor_thread.start()
        server_thread.start()
        announced = False
        while not stop.wait(0.2):
            if not announced and server.started:
                print(
                    f"icgd serving http://{args.host}:{args.port} (storage {storage}, "
                    f"{args.workers} worker slot(s)); Ctrl-C stops",
                    file=sys.stderr,
                    flush=True,
                )
                announced = True
            if not server_thread.is_alive():
                print("icgd serve: the HTTP server stopped (see the log above)", file=sys.stderr)
                return EXIT_FAILED
            if supervisor_thread is not None and not supervisor_thread.is_alive():
                print("icgd serve: the worker supervisor stopped (see the log)", file=sys.stderr)
                return EXIT_FAILED
        print("icgd serve: stopping", file=sys.stderr, flush=True)
        return 0
    finally:
        server.should_exit = True
        if server_thread.is_alive():
            server_thread.join()
        if supervisor is not None and supervisor_thread is not None:
            supervisor.stop()
            supervisor_thread.join()
        for sig, before in previous.items():
            signal.signal(sig, before)
