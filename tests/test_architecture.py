"""The layout's dependency rules (DESIGN.md §2), checked on the import graph of the source."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
WEB = {"fastapi", "starlette", "uvicorn", "httpx", "aiohttp", "flask"}


def _imports(package: str) -> dict[Path, set[str]]:
    """Top-level and function-level imports of every module in ``package``."""
    found: dict[Path, set[str]] = {}
    for path in (ROOT / package).rglob("*.py"):
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module)
        found[path] = names
    return found


def _roots(names: set[str]) -> set[str]:
    return {name.split(".")[0] for name in names}


def test_core_imports_no_service_worker_client_or_web_framework():
    for path, names in _imports("icgd_core").items():
        bad = _roots(names) & ({"worker", "service", "icgd"} | WEB)
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_store_imports_only_stdlib_and_driver():
    allowed = set(sys.stdlib_module_names) | {"psycopg", "worker"}
    for path, names in _imports("worker/store").items():
        bad = {n for n in names if n.split(".")[0] not in allowed}
        bad |= {n for n in names if n.startswith("worker.") and not n.startswith("worker.store")}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


# The service uses the job store, and the bounded probe child that it shares with the worker's
# value scan (one home: worker.probe_runner, standard library + worker.store.layout only).
_SERVICE_FROM_WORKER = ("worker.store", "worker.probe_runner")


def test_service_uses_only_the_store_and_the_probe_runner_from_worker():
    for path, names in _imports("service").items():
        mine = {n for n in names if n.split(".")[0] == "worker"}
        bad = {n for n in mine if not n.startswith(_SERVICE_FROM_WORKER)}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_the_probe_runner_imports_the_core_only_in_its_child():
    """Top-level imports of worker.probe_runner: the standard library and worker.store."""
    tree = ast.parse((ROOT / "worker" / "probe_runner.py").read_text())
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    bad = {
        n
        for n in names
        if n.split(".")[0] not in sys.stdlib_module_names and not n.startswith("worker.store")
    }
    assert not bad, f"worker/probe_runner.py imports {sorted(bad)} at module level"


@pytest.mark.parametrize("module", ["icgd", "icgd.client", "icgd.cli"])
def test_client_imports_light(module):
    """Importing the client (and building the CLI) loads neither FastAPI nor the numerics."""
    code = (
        "import sys, importlib; importlib.import_module(sys.argv[1]);"
        "import icgd.cli as c; c._parser();"
        "heavy = {'fastapi', 'starlette', 'numpy', 'scipy', 'icgd_core', 'zarr', 'h5py'};"
        "print(sorted(heavy & {m.split('.')[0] for m in sys.modules}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, module], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def _fft_uses(path: Path) -> list[str]:
    """Where a module reaches an FFT library itself: imports of ``numpy.fft``/``scipy.fft``
    and attribute chains ``np.fft.…``/``numpy.fft.…``/``scipy.fft.…`` (docstrings excepted)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if a.name in ("numpy.fft", "scipy.fft")]
        elif isinstance(node, ast.ImportFrom) and node.module in ("numpy.fft", "scipy.fft"):
            found.append(f"from {node.module} import …")
        elif (isinstance(node, ast.Attribute) and node.attr == "fft"
              and isinstance(node.value, ast.Name) and node.value.id in ("np", "numpy", "scipy")):
            found.append(f"{node.value.id}.fft (line {node.lineno})")
    return found


def test_every_transform_of_the_core_goes_through_its_fft_module():
    """One FFT module (``icgd_core.fft``): one library, one convention, one place to change."""
    home = ROOT / "icgd_core" / "fft.py"
    bad = {
        str(path.relative_to(ROOT)): uses
        for path in (ROOT / "icgd_core").rglob("*.py")
        if path != home and (uses := _fft_uses(path))
    }
    assert not bad, f"FFT library used outside icgd_core/fft.py: {bad}"
    assert _fft_uses(home), "the check finds nothing even in the FFT module itself"
