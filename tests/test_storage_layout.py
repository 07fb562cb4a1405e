"""One storage layout (`worker.store.layout`): its paths, its name checks, and a search of the
source of ``service/`` and ``worker/`` for storage paths built by hand anywhere else."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from worker.store.layout import (
    PREVIEW_NAMES,
    PREVIEW_SUFFIXES,
    Layout,
    check_file_name,
    new_key,
    path_names,
    safe_join,
    scrub_paths,
)

ROOT = Path(__file__).resolve().parents[1]
LAYOUT_MODULE = ROOT / "worker" / "store" / "layout.py"

# Folder and file names of the layout: a path joined from one of them is hand-built.
_SEGMENTS = {"uploads", "datasets", "jobs", "parts", "checkpoint", "results.zarr", "previews",
             "logs", "report.html"}
# Names that mean the storage layout wherever they appear as a string (docstrings aside).
_NAMES = {"results.zarr", "report.html"}
# Pieces of an f-string that make it a storage file name (part files, logs, readiness probe).
_PIECES = re.compile(r"\.part$|^attempt-|^\.readyz-")


def _docstrings(tree: ast.AST) -> set[int]:
    """ids of the string constants that are docstrings (modules, classes, functions, attributes)."""
    found: set[int] = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if not isinstance(body, list):
            continue
        for statement in body:
            if (isinstance(statement, ast.Expr) and isinstance(statement.value, ast.Constant)
                    and isinstance(statement.value.value, str)):
                found.add(id(statement.value))
    return found


def _is_token_hex(node: ast.AST) -> bool:
    func = node.func if isinstance(node, ast.Call) else None
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
    return name == "token_hex"


def _operand_problem(node: ast.AST) -> str | None:
    """Why one operand of a ``/`` join is a hand-built storage path (None when it is not)."""
    if isinstance(node, ast.Constant) and node.value in _SEGMENTS:
        return f"joins {node.value!r}"
    if isinstance(node, ast.JoinedStr):
        pieces = [v.value for v in node.values if isinstance(v, ast.Constant)]
        if any(_PIECES.search(p) for p in pieces):
            return f"joins an f-string with {pieces!r}"
    if any(_is_token_hex(n) for n in ast.walk(node)):
        return "joins a token_hex name"
    return None


def hand_built_paths(source: str, filename: str = "<source>") -> list[str]:
    """Every storage path ``source`` builds by hand: ``/`` joins of layout names, f-strings
    of part, log or probe files or random names, layout file names as strings, and a copy of
    the preview names."""
    tree = ast.parse(source, filename=filename)
    docstrings = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        where = f"{filename}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            for operand in (node.left, node.right):
                problem = _operand_problem(operand)
                if problem:
                    found.append(f"{where}: {problem}")
        elif (isinstance(node, ast.Constant) and isinstance(node.value, str)
              and id(node) not in docstrings and node.value in _NAMES):
            found.append(f"{where}: the layout's name {node.value!r}")
        elif (isinstance(node, ast.Tuple) and len(node.elts) == len(PREVIEW_NAMES)
              and all(isinstance(e, ast.Constant) for e in node.elts)
              and tuple(e.value for e in node.elts) == PREVIEW_NAMES):
            found.append(f"{where}: a copy of PREVIEW_NAMES")
    return found


def test_no_storage_path_is_built_outside_the_layout():
    found = []
    for package in ("service", "worker"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if path != LAYOUT_MODULE:
                found += hand_built_paths(path.read_text(), str(path.relative_to(ROOT)))
    assert not found, "build these paths with worker.store.layout.Layout:\n" + "\n".join(found)


@pytest.mark.parametrize(
    "line",
    [
        'p = storage / "jobs" / job_id',
        'p = job_dir / "checkpoint"',
        'p = root / "datasets" / key',
        'p = state.layout.uploads / f"{secrets.token_hex(16)}.part"',
        "p = layout.datasets / secrets.token_hex(16)",
        'p = job_dir / "logs" / f"attempt-{n}.log"',
        'p = root / f".readyz-{key}"',
        'REPORT = "report.html"',
        'names = ("phase", "amplitude", "probe", "positions", "error")',
    ],
)
def test_the_search_finds_each_kind_of_hand_built_path(line):
    assert hand_built_paths(line)


def test_the_search_leaves_docstrings_urls_and_other_names_alone():
    source = (
        '"""Writes ``jobs/<id>/report.html``."""\n'
        'links = {"jobs": url, "results": other}\n'
        'png = folder / f"{name}.png"\n'
        'tmp = path.with_name(f".{path.name}.{secrets.token_hex(8)}.tmp")\n'
    )
    assert hand_built_paths(source) == []


# -- the layout itself ------------------------------------------------------------------------


def test_paths_of_one_job(tmp_path):
    layout = Layout(tmp_path)
    job = layout.job_dir("j1")
    assert job == tmp_path / "jobs" / "j1"
    assert layout.checkpoint_dir("j1").parent == job
    assert layout.results_dir("j1") == job / "results.zarr"
    assert layout.report_file("j1") == job / "report.html"
    assert layout.log_file("j1", 3) == job / "logs" / "attempt-3.log"
    assert layout.preview_file("j1", "phase") == job / "previews" / "phase.png"
    assert layout.preview_file("j1", "error", ".thumb.png") == job / "previews" / "error.thumb.png"
    everything = [layout.checkpoint_dir("j1"), layout.results_dir("j1"), layout.previews_dir("j1"),
                  layout.report_file("j1"), layout.logs_dir("j1")]
    assert len({p.name for p in everything}) == len(everything)


@pytest.mark.parametrize(("name", "suffix"), [("phase.png", ".png"), ("../x", ".png"),
                                              ("phase", ".exe"), ("phase", "")])
def test_preview_file_refuses_names_outside_the_table(tmp_path, name, suffix):
    with pytest.raises(ValueError, match="no preview"):
        Layout(tmp_path).preview_file("j1", name, suffix)


def test_uploads_and_datasets_get_fresh_random_keys(tmp_path):
    layout = Layout(tmp_path)
    keys = {new_key() for _ in range(100)}
    assert len(keys) == 100
    assert all(re.fullmatch(r"[0-9a-f]{32}", k) for k in keys)
    part = layout.new_part_file()
    assert part.parent == layout.uploads
    assert part.suffix == ".part"
    assert re.fullmatch(r"[0-9a-f]{32}", part.stem)
    assert part != layout.new_part_file()
    assert layout.part_file("abc") == tmp_path / "uploads" / "abc.part"
    assert layout.dataset_file("k", "scan.mib") == layout.dataset_dir("k") / "scan.mib"
    assert layout.dataset_dir("k").parent == layout.datasets == tmp_path / "datasets"
    probe = layout.readiness_probe_file()
    assert probe.parent == tmp_path
    assert probe.name.startswith(".")
    assert probe != layout.readiness_probe_file()


def test_create_makes_the_top_folders_once(tmp_path):
    layout = Layout(tmp_path / "storage")
    layout.create()
    layout.create()
    assert sorted(p.name for p in layout.root.iterdir()) == ["datasets", "jobs", "uploads"]


def test_preview_tables():
    assert PREVIEW_NAMES == ("phase", "amplitude", "probe", "positions", "error")
    assert PREVIEW_SUFFIXES[0] == ".png"


@pytest.mark.parametrize("name", ["", "a/b", "a\\b", "..x", ".hidden", "x" * 256, "a b", "é.h5"])
def test_unsafe_file_names_are_refused(name):
    assert check_file_name(name) is not None


@pytest.mark.parametrize("name", ["scan.mib", "scan.hdr", "a_b-c+d=e@f.h5", "x" * 255])
def test_safe_file_names_pass(name):
    assert check_file_name(name) is None


def test_safe_join_stays_inside(tmp_path):
    (tmp_path / "store" / "a").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    (tmp_path / "store" / "link").symlink_to(tmp_path / "outside")
    root = tmp_path / "store"
    assert safe_join(root, "a/zarr.json") == (root / "a" / "zarr.json").resolve()
    for key in ["", "/etc/passwd", "../outside", "a/../../x", "a//b", "./a", "a\\b", "a\x00",
                "link/x"]:
        assert safe_join(root, key) is None, key


def test_scrub_paths_shows_names_not_server_paths():
    entries = [{"name": "scan.mib", "path": "/srv/d/k/scan.mib"},
               {"name": "scan.hdr", "path": "/srv/d/k/scan.hdr"},
               {"path": "/srv/d/k/other.bin"}, {"name": "nowhere.h5"}]
    names = path_names(entries)
    assert names == {"/srv/d/k/scan.mib": "scan.mib", "/srv/d/k/scan.hdr": "scan.hdr",
                     "/srv/d/k/other.bin": "other.bin"}
    value = {"reason": "/srv/d/k/scan.mib: header /srv/d/k/scan.hdr missing",
             "files": ["/srv/d/k/other.bin", 3], "n": 1}
    assert scrub_paths(value, names) == {"reason": "scan.mib: header scan.hdr missing",
                                         "files": ["other.bin", 3], "n": 1}
    # the longer path wins over its prefix
    nested = {"/srv/d": "d", "/srv/d/k/scan.mib": "scan.mib"}
    assert scrub_paths("at /srv/d/k/scan.mib", nested) == "at scan.mib"
    assert value["reason"].startswith("/srv")  # the input is left as it was
