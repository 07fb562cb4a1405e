"""Write a reconstruction result as a zarr v3 group, atomically (DESIGN.md §7).

Layout: ``object`` (complex64, chunked), ``probe``, ``positions/{nominal, calibrated, final}``,
``positions/history/<stage>``, ``shifts/{affine, line, lpf, hpf, unconstrained}``,
``metrics/{error, position_update_rms}``, optional ``analysis/<name>`` (the precision
analysis: ``positions_A``, ``species``, ``displacements_A``, ...); attributes hold the config,
the dataset sha256, the software version, timings, the calibration, the ``upsample`` decision
(factor, rule and evidence), the LPF cut-off, the iteration each stage ended at
(``stage_ends``) and why a stage ended before its count (``stopped_early``, under
``schedule.stopping = converged``), and (from the worker) the ``precision`` summary.
The group is written into a temporary sibling directory and renamed into place, so a reader
never sees half a result.
"""

import json
import os
import shutil
import uuid
import warnings
from collections.abc import Mapping
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from icgd_core.workflow_types import ReconstructionResult

__all__ = ["RESULT_KEYS", "software_version", "write_results"]

RESULT_KEYS = (
    "object",
    "probe",
    "positions/nominal",
    "positions/calibrated",
    "positions/final",
    "shifts/affine",
    "shifts/line",
    "shifts/lpf",
    "shifts/hpf",
    "shifts/unconstrained",
    "metrics/error",
    "metrics/position_update_rms",
)

_OBJECT_CHUNK = 256


def software_version() -> str:
    """The installed icgd version."""
    try:
        return version("icgd")
    except PackageNotFoundError:
        return "unknown"


def _write_array(group: zarr.Group, key: str, data: np.ndarray, **attrs: Any) -> None:
    parent, _, name = key.rpartition("/")
    target = group.require_group(parent) if parent else group
    chunks = tuple(min(s, _OBJECT_CHUNK) for s in data.shape) if data.ndim else ()
    array = target.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunks)
    array[...] = data
    array.attrs.update(attrs)


def write_results(
    result: ReconstructionResult,
    path: str | os.PathLike[str],
    *,
    attrs: Mapping[str, Any] | None = None,
    analysis: Mapping[str, np.ndarray | tuple[np.ndarray, Mapping[str, Any]]] | None = None,
) -> Path:
    """Write ``result`` to the zarr group at ``path`` (replacing it whole) and return the path.

    ``attrs`` adds root attributes (e.g. the dataset sha256, the job id, a ``precision``
    summary). ``analysis`` adds arrays ``analysis/<name>``: an array, or ``(array, attrs)``.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    temporary = final.parent / f".{final.name}.tmp-{uuid.uuid4().hex}"
    try:
        group = zarr.open_group(str(temporary), mode="w", zarr_format=3)
        unit = {"unit": "Å", "order": "(y, x)"}
        _write_array(group, "object", result.object, pixel_size_A=result.pixel_size_A,
                     origin_A=list(map(float, result.object_origin_A)))
        _write_array(group, "probe", result.probe, pixel_size_A=result.pixel_size_A)
        _write_array(group, "positions/nominal", result.positions_nominal_A, **unit)
        _write_array(group, "positions/calibrated", result.positions_calibrated_A, **unit)
        _write_array(group, "positions/final", result.positions_final_A, **unit)
        for stage, positions in result.positions_history.items():
            _write_array(group, f"positions/history/{stage}", positions, **unit)
        for name, shifts in result.shifts.items():
            _write_array(group, f"shifts/{name}", shifts, **unit)
        _write_array(group, "metrics/error", np.asarray(result.error, dtype=np.float64),
                     definition="Σ(|Ψ|−√I)² / ΣI per iteration")
        _write_array(group, "metrics/position_update_rms",
                     np.asarray(result.position_update_rms_A, dtype=np.float64), unit="Å")
        for name, entry in (analysis or {}).items():
            data, extra = entry if isinstance(entry, tuple) else (entry, {})
            _write_array(group, f"analysis/{name}", np.asarray(data), **dict(extra))
        root_attrs: dict[str, Any] = {
            "config": json.loads(result.config_json),
            "software_version": software_version(),
            "timings_s": dict(result.timings_s),
            "completed": result.completed,
            "stage": result.stage,
            "iteration": result.iteration,
            "k_cut_invA": result.k_cut_invA,
            "pixel_size_A": result.pixel_size_A,
            "object_origin_A": list(map(float, result.object_origin_A)),
            "calibration": result.calibration,
            "upsample": result.upsample,
            "stage_ends": dict(result.stage_ends),
            "stopped_early": dict(result.stopped_early),
        }
        root_attrs.update(attrs or {})
        group.attrs.update(root_attrs)
        with warnings.catch_warnings():
            # Consolidated metadata lets a remote reader open the group in one request; zarr
            # warns that it is a zarr-python extension of the v3 spec, which we accept.
            warnings.filterwarnings("ignore", message="Consolidated metadata", category=UserWarning)
            zarr.consolidate_metadata(str(temporary))
        _replace_directory(temporary, final)
    finally:
        if temporary.exists():
            shutil.rmtree(temporary, ignore_errors=True)
    return final


def _replace_directory(source: Path, target: Path) -> None:
    """Move ``source`` to ``target``; an existing ``target`` is swapped out first."""
    if not target.exists():
        os.replace(source, target)
        return
    old = target.parent / f".{target.name}.old-{uuid.uuid4().hex}"
    os.replace(target, old)
    os.replace(source, target)
    shutil.rmtree(old, ignore_errors=True)
