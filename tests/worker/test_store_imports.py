"""`worker.store` imports only the standard library (psycopg only for PostgreSQL, lazily)."""

from __future__ import annotations

import json
import subprocess
import sys

_PROBE = """
import json, sys
before = set(sys.modules)
import worker.store
store = worker.store.open_store(sys.argv[1])
store.create_token("u")
store.close()
print(json.dumps(sorted(set(sys.modules) - before)))
"""


def test_store_imports_nothing_but_the_standard_library(tmp_path) -> None:
    url = f"sqlite://{tmp_path / 'jobs.db'}"
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, url], capture_output=True, text=True, check=True
    ).stdout
    loaded = {name.split(".")[0] for name in json.loads(out)}
    foreign = loaded - set(sys.stdlib_module_names) - {"worker"}
    assert foreign == set()
    inside = {name for name in json.loads(out) if name.startswith("worker")}
    assert {n for n in inside if n != "worker" and not n.startswith("worker.store")} == set()
    assert {"worker.store._jobs", "worker.store.sqlite"} <= inside
    assert "worker.store.postgres" not in inside  # no PostgreSQL code for a SQLite store
