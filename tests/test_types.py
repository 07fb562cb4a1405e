"""The type checker passes where the project asks for it (`[tool.mypy]` in pyproject.toml:
the service, the worker, the client and the numerical core with mypy's default rules plus
unused ``type: ignore`` comments, the job store and most of the core strictly), and that
configuration does catch type errors."""

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "pyproject.toml"

# Modules written into a scratch folder, each with one error the configuration must report
# (path → error code); the `_loose.py` modules, outside the strict ones, are fine under the
# default rules.
_LOOSE = "def f(x):\n    return x\n"
_PLANTED = {
    "service/_wrong_return.py": ("def f() -> int:\n    return 'one'\n", "return-value"),
    "icgd/_unused_ignore.py": ("x: int = 1  # type: ignore[assignment]\n", "unused-ignore"),
    "worker/_loose.py": (_LOOSE, None),
    "worker/store/_untyped.py": (_LOOSE, "no-untyped-def"),
    "icgd_core/io/_untyped.py": (_LOOSE, "no-untyped-def"),
    "icgd_core/analysis/_any_return.py": (
        "from typing import Any\n\n\ndef f(x: Any) -> int:\n    return x\n",
        "no-any-return",
    ),
    "icgd_core/engine/_loose.py": (_LOOSE, None),
}


def _mypy(cwd: Path, cache: Path, *files: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "mypy", "--config-file", str(CONFIG), "--cache-dir", str(cache),
         *files],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_mypy_passes_on_the_configured_packages(tmp_path: Path) -> None:
    files = tomllib.loads(CONFIG.read_text())["tool"]["mypy"]["files"]
    assert {"worker", "service", "icgd", "icgd_core"} <= set(files)
    done = _mypy(ROOT, tmp_path / "cache")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "Success: no issues found" in done.stdout


def test_the_configuration_reports_planted_errors(tmp_path: Path) -> None:
    """Each planted error is reported where it was planted, with its code (the store's
    strict rules included), and nothing else is."""
    src = tmp_path / "src"
    for name, (text, _) in _PLANTED.items():
        path = src / name
        path.parent.mkdir(parents=True, exist_ok=True)
        for package in (path.parent, *path.parent.parents):
            if package == src:
                break
            (package / "__init__.py").touch()
        path.write_text(text)
    done = _mypy(src, tmp_path / "cache", *_PLANTED)
    assert done.returncode == 1, done.stdout + done.stderr
    found = set(re.findall(r"^([\w/]+\.py):\d+: error: .*\[([\w-]+)\]$", done.stdout, re.M))
    expected = {(name, code) for name, (_, code) in _PLANTED.items() if code is not None}
    assert found == expected, done.stdout + done.stderr
