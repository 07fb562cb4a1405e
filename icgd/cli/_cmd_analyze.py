"""``icgd analyze RESULTS [--json]``: the precision analysis stored in a results store.

RESULTS is a results store: a local ``.zarr`` folder (a job's ``results.zarr``), a results
zip (``icgd download``), or a job's zarr URL
(``http://HOST/v1/jobs/<id>/results/zarr``; ``--token`` or ``ICGD_TOKEN`` for the server).
The command prints what the worker measured (the root attribute ``precision`` and the
``analysis/…`` arrays): whether the analysis was measured or declined and why, the bond-length
and angle statistics of the species pair (mean ± std, pm and degrees), the number of columns
and the RMS displacement from the fitted ideal lattice. It reads only metadata, so it needs
neither zarr nor numpy.

Results written before the analysis existed, or by ``icgd reconstruct`` (no worker), hold
none: the command says so and exits 1, unless ``--recompute`` runs the analysis anew on the
store's object (needs the numerical core, ``pip install 'icgd[worker]'``; nothing is written
back). Exit code 2 when RESULTS is not a
results store.
"""

import argparse
import json
import math
import re
import sys
import zipfile
from pathlib import Path
from typing import Any

from icgd.cli import EXIT_FAILED, EXIT_OK
from icgd.cli._client_commands import emit, guarded

__all__ = ["load_stored", "register", "summarise"]

_JOB_URL = re.compile(r"^(?P<base>https?://.+?)/v1/jobs/(?P<job>[^/?#]+)(?:/results(?:/zarr)?)?/?$")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "analyze",
        help="print the precision analysis (bond lengths, angles, columns) stored in results",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "results", metavar="RESULTS", help="results .zarr folder, results .zip, or a job's zarr URL"
    )
    parser.add_argument("--json", action="store_true", help="one JSON document on stdout")
    parser.add_argument(
        "--token", default=None, help="API token for a URL (default: $ICGD_TOKEN)"
    )
    parser.add_argument(
        "--recompute",
        action="store_true",
        help="run the analysis anew on the store's object when none is stored (needs the core)",
    )
    parser.set_defaults(run=_run)


# -- reading the stored analysis -------------------------------------------------------------


def _arrays_of(metadata: dict[str, Any]) -> dict[str, list[int]]:
    """``analysis/<name>`` → shape, from a root ``zarr.json``'s consolidated metadata."""
    nodes = ((metadata.get("consolidated_metadata") or {}).get("metadata")) or {}
    return {
        key: list(node.get("shape") or [])
        for key, node in nodes.items()
        if key.startswith("analysis/") and isinstance(node, dict)
        and node.get("node_type") == "array"
    }


def _from_folder(path: Path) -> tuple[dict[str, Any], dict[str, list[int]]]:
    root = path / "zarr.json"
    if not root.is_file():
        raise ValueError(f"{path}: not a zarr store (no zarr.json); give a results .zarr folder")
    metadata = json.loads(root.read_text(encoding="utf-8"))
    arrays = _arrays_of(metadata)
    if not arrays and (path / "analysis").is_dir():
        for node in sorted((path / "analysis").glob("*/zarr.json")):
            arrays[f"analysis/{node.parent.name}"] = list(
                json.loads(node.read_text(encoding="utf-8")).get("shape") or []
            )
    return dict(metadata.get("attributes") or {}), arrays


def _from_zip(path: Path) -> tuple[dict[str, Any], dict[str, list[int]]]:
    with zipfile.ZipFile(path) as archive:
        names = set(archive.namelist())
        prefix = next((p for p in ("results.zarr/", "") if f"{p}zarr.json" in names), None)
        if prefix is None:
            raise ValueError(f"{path}: no results store in this zip (no results.zarr/zarr.json)")
        metadata = json.loads(archive.read(f"{prefix}zarr.json").decode("utf-8"))
        arrays = _arrays_of(metadata)
        if not arrays:
            for name in sorted(names):
                inner = name.removeprefix(prefix)
                parts = inner.split("/")
                if len(parts) == 3 and parts[0] == "analysis" and parts[2] == "zarr.json":
                    node = json.loads(archive.read(name).decode("utf-8"))
                    arrays[f"analysis/{parts[1]}"] = list(node.get("shape") or [])
    return dict(metadata.get("attributes") or {}), arrays


def _from_url(url: str, token: str | None) -> tuple[dict[str, Any], dict[str, list[int]]]:
    from icgd.client._client import Client

    match = _JOB_URL.match(url)
    if match:  # the job's manifest: typed errors (404 no results, 401, ...) and no zarr needed
        with Client(match["base"], token) as client:
            manifest = client.job(match["job"]).results_manifest()
        arrays = {
            a["key"]: list(a.get("shape") or [])
            for a in manifest.get("arrays") or ()
            if str(a.get("key", "")).startswith("analysis/")
        }
        return dict(manifest.get("attributes") or {}), arrays
    with Client(url.rstrip("/"), token) as client:
        metadata = client._transport.request("GET", "zarr.json").json()
    return dict(metadata.get("attributes") or {}), _arrays_of(metadata)


def load_stored(source: str, token: str | None = None) -> tuple[dict[str, Any],
                                                                  dict[str, list[int]]]:
    """The root attributes and the ``analysis/…`` array shapes of a results store (a folder,
    a zip or a URL), read from its metadata only."""
    if source.startswith(("http://", "https://")):
        return _from_url(source, token)
    path = Path(source).expanduser()
    if path.is_dir():
        return _from_folder(path)
    if path.is_file() and zipfile.is_zipfile(path):
        return _from_zip(path)
    what = "not a zip or a zarr folder" if path.exists() else "not found"
    raise ValueError(f"{source}: {what}; give a results .zarr folder, .zip or job zarr URL")


# -- presenting it ---------------------------------------------------------------------------


def _float(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def summarise(precision: dict[str, Any], arrays: dict[str, list[int]] | None = None) -> dict:
    """The stored ``precision`` summary as the command reports it (JSON-ready)."""
    pair = [str(s) for s in precision.get("pair") or ()] or ["?", "?"]
    a, b = [*pair, "?"][:2]
    out: dict[str, Any] = {
        "status": precision.get("status", "unknown"),
        "reason": precision.get("reason"),
    }
    if precision.get("region_lo_A") is not None:
        out["region_lo_A"] = precision.get("region_lo_A")
        out["region_hi_A"] = precision.get("region_hi_A")
    if out["status"] == "measured":
        counts = precision.get("species_counts") or {}
        out.update(
            n_columns=precision.get("n_columns"),
            n_flagged=precision.get("n_flagged"),
            species_counts=dict(counts) if isinstance(counts, dict) else counts,
            pairs=[
                {
                    "pair": [a, b],
                    "bond": f"{a}–{b}",
                    "n_bonds": precision.get("n_bonds"),
                    "distance_mean_pm": _float(precision.get("distance_mean_pm")),
                    "distance_std_pm": _float(precision.get("distance_std_pm")),
                    "angle": f"{b}–{a}–{b}",
                    "n_angles": precision.get("n_angles"),
                    "angle_mean_deg": _float(precision.get("angle_mean_deg")),
                    "angle_std_deg": _float(precision.get("angle_std_deg")),
                }
            ],
            displacement_rms_pm=_float(precision.get("displacement_rms_pm")),
            lattice_basis_A=precision.get("lattice_basis_A"),
        )
    if arrays is not None:
        out["arrays"] = dict(sorted(arrays.items()))
    return out


def _pm(mean: float | None, std: float | None, unit: str) -> str:
    if mean is None:
        return "n/a"
    return f"{mean:.2f} ± {std:.2f} {unit}" if std is not None else f"{mean:.2f} {unit}"


def _text(source: str, summary: dict[str, Any]) -> str:
    status = summary["status"]
    lines = [f"precision analysis of {source}: {status}"]
    if summary.get("recomputed"):
        lines[0] += " (recomputed now, not stored)"
    if status != "measured":
        lines.append(f"  reason               {summary.get('reason') or 'none given'}")
    lo, hi = summary.get("region_lo_A"), summary.get("region_hi_A")
    if lo and hi and len(lo) == 2 and len(hi) == 2:
        lines.append(f"  region (y, x)        ({lo[0]:.2f}, {lo[1]:.2f}) – "
                     f"({hi[0]:.2f}, {hi[1]:.2f}) Å")
    if status == "measured":
        flagged = summary.get("n_flagged")
        lines.append(f"  columns              {summary.get('n_columns')}"
                     + (f" fitted, {flagged} flagged" if flagged is not None else ""))
        counts = summary.get("species_counts") or {}
        if isinstance(counts, dict) and counts:
            lines.append("  species              "
                         + ", ".join(f"{k}: {v}" for k, v in counts.items()))
        for pair in summary.get("pairs") or ():
            lines.append(f"  {pair['bond'] + ' distance':<21}"
                         f"{_pm(pair['distance_mean_pm'], pair['distance_std_pm'], 'pm')}"
                         f"  ({pair['n_bonds']} bonds)")
            lines.append(f"  {pair['angle'] + ' angle':<21}"
                         f"{_pm(pair['angle_mean_deg'], pair['angle_std_deg'], 'deg')}"
                         f"  ({pair['n_angles']} angles)")
        rms = summary.get("displacement_rms_pm")
        lines.append("  displacement RMS     "
                     + (f"{rms:.2f} pm" if rms is not None else "n/a")
                     + " (from the fitted ideal lattice)")
    arrays = summary.get("arrays") or {}
    if arrays:
        lines.append("  arrays               "
                     + ", ".join(f"{k} {'×'.join(map(str, v)) or 'scalar'}"
                                 for k, v in arrays.items()))
    return "\n".join(lines)


# -- running it anew -------------------------------------------------------------------------


def _recompute(source: str, token: str | None) -> dict[str, Any]:
    """The worker's analysis of the store's object, now (nothing is written back)."""
    try:
        import numpy as np
        import zarr

        from worker.report import analyse_precision
    except ImportError as exc:
        raise ValueError(
            f"--recompute needs the numerical core ({exc.name} is missing): "
            "pip install 'icgd[worker]'"
        ) from exc
    from types import SimpleNamespace

    match = _JOB_URL.match(source) if source.startswith(("http://", "https://")) else None
    store = None
    if match:
        from icgd.client._client import Client

        with Client(match["base"], token) as client:
            group = client.job(match["job"]).results()
            return _analyse(group, np, analyse_precision, SimpleNamespace)
    path = Path(source).expanduser()
    if path.is_file():
        store = zarr.storage.ZipStore(path, mode="r")
        group = zarr.open_group(store, mode="r", path="results.zarr")
    else:
        group = zarr.open_group(str(path), mode="r")
    try:
        return _analyse(group, np, analyse_precision, SimpleNamespace)
    finally:
        if store is not None:
            store.close()


def _analyse(group, np, analyse_precision, namespace) -> dict[str, Any]:
    attrs = dict(group.attrs)
    result = namespace(
        config_json=json.dumps(attrs.get("config") or {}),  # its ``analysis`` section
        completed=bool(attrs.get("completed", True)),
        pixel_size_A=float(attrs.get("pixel_size_A") or group["object"].attrs["pixel_size_A"]),
        object_origin_A=np.asarray(attrs.get("object_origin_A") or (0.0, 0.0), dtype=np.float64),
        positions_final_A=np.asarray(group["positions/final"][:], dtype=np.float64),
        object=np.asarray(group["object"][:]),
    )
    return analyse_precision(result).summary()


# -- the command -----------------------------------------------------------------------------


@guarded
def _run(args: argparse.Namespace) -> int:
    attrs, arrays = load_stored(args.results, args.token)
    precision = attrs.get("precision")
    if isinstance(precision, str):  # tolerate a summary stored as a JSON string
        try:
            precision = json.loads(precision)
        except ValueError:
            precision = None
    recomputed = False
    if not isinstance(precision, dict) and args.recompute:
        precision, arrays, recomputed = _recompute(args.results, args.token), {}, True
    if not isinstance(precision, dict):
        message = (
            f"{args.results} holds no precision analysis (results written before the worker "
            "ran one, or without a worker); `icgd analyze --recompute` runs it anew where the "
            "numerical core is installed"
        )
        if args.json:
            emit(args, {"source": args.results, "status": "absent", "reason": message}, "")
        print(f"icgd analyze: {message}", file=sys.stderr)
        return EXIT_FAILED
    summary = {"source": args.results, **summarise(precision, None if recomputed else arrays)}
    if recomputed:
        summary["recomputed"] = True
    emit(args, summary, _text(args.results, summary))
    return EXIT_OK
