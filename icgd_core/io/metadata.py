"""What a dataset file says about its acquisition, without reading a frame (``icgd inspect``).

Everything goes through the same readers as :func:`icgd_core.io.probe_file`, so the same rules
hold: no HDF5 link, external storage or virtual dataset is followed out of the file, zarr keys
stay in the store, a Merlin .hdr is paired only with the .mib beside it.
"""

from pathlib import Path
from typing import Any

from icgd_core.config import AxisOrder, DataConfig, DataFormat
from icgd_core.io._source import FrameSource
from icgd_core.io.errors import DatasetError
from icgd_core.io.probe_file import open_source, plan_scan

__all__ = ["EXPERIMENT_KEYS", "read_metadata"]

EXPERIMENT_KEYS = (
    "energy_eV",
    "semiangle_mrad",
    "defocus_A",
    "detector_pixel_mrad",
    "detector_pixel_invA",
    "scan_step_A",
)
"""Metadata keys that are :class:`icgd_core.config.ExperimentConfig` fields of the same name."""
_DEFAULT_ORDERS = (AxisOrder.FRAMES_FIRST, AxisOrder.SCAN_SCAN_DET_DET)


def _scan_source(src: FrameSource, data: DataConfig) -> str | None:
    if data.scan_shape is not None:
        return "data.scan_shape"
    if src.scan_shape_in_file is not None and data.frame_offset == 0:
        return "the array's shape"
    if src.declared_scan_shape is not None:
        return src.declared_scan_source
    return None


def read_metadata(path: str | Path, data: DataConfig | None = None) -> dict[str, Any]:
    """Format, layout, scan and detector shape, and acquisition settings of ``path``, read from
    headers and attributes only (never a frame), with a suggested config fragment.

    Returns a JSON-ready dict: ``path, format, dataset_path, shape`` (as stored), ``dtype,
    axis_order, axis_order_source, detector_transform, n_frames, scan_shape, scan_shape_source,
    detector_shape, frames_skipped`` (``data.frame_offset``), ``extra_frames`` (frames beyond
    the scan: leading trigger frames, usually), ``metadata`` (``energy_eV, semiangle_mrad,
    scan_step_A, detector_pixel_mrad | detector_pixel_invA, defocus_A, camera_length_mm,
    detector``... whatever the file carries), ``header`` (raw header fields), ``problems``
    (what would stop a load, each naming the fix) and ``suggested_config`` (``experiment`` and
    ``data`` sections to start a config from). Raises :class:`DatasetError` for a file no
    reader can open (the same errors as :func:`icgd_core.io.probe_file`).
    """
    data = DataConfig() if data is None else data
    with open_source(path, data) as src:
        described = src.describe()
        layout = described.get("layout") or {}
        found = dict(described.get("metadata") or {})
        problems: list[str] = []
        scan_shape = None
        extra = None
        try:
            plan = plan_scan(src, data, require_scan=False)
            scan_shape = plan.scan_shape
            if plan.recorded_scan_shape is not None:
                ny, nx = plan.recorded_scan_shape
                extra = src.n_frames - data.frame_offset - ny * nx
        except DatasetError as exc:
            problems.append(str(exc))
            declared = src.declared_scan_shape or src.scan_shape_in_file
            if declared is not None:
                scan_shape = declared
                extra = src.n_frames - data.frame_offset - declared[0] * declared[1]
        if scan_shape is None and not problems:
            problems.append(
                f"{src.location}: {src.n_frames} frames and no scan shape in the file: set "
                "data.scan_shape"
            )
        order_source: str | None
        if data.axis_order is not AxisOrder.AUTO:
            order_source = "data.axis_order"
        elif layout.get("order"):
            order_source = layout.get("source")
        elif src.format is DataFormat.MIB:
            order_source = "the format: Merlin frames follow one another"
        else:
            order_source = "default: no metadata names the axes, the shape is unambiguous"
        # EMPAD has no data.format of its own: ``auto`` reads it
        fmt = src.format.value if isinstance(src.format, DataFormat) else DataFormat.AUTO.value
        suggested_data: dict[str, Any] = {"format": fmt}
        if src.dataset_path is not None:
            suggested_data["dataset_path"] = src.dataset_path
        if scan_shape is not None and len(src.shape) == 3:
            suggested_data["scan_shape"] = list(scan_shape)
        if extra and extra > 0:
            suggested_data["frame_offset"] = data.frame_offset + extra
        if src.axis_order not in _DEFAULT_ORDERS:
            suggested_data["axis_order"] = src.axis_order.value
        if data.detector_transform.value != "identity":
            suggested_data["detector_transform"] = data.detector_transform.value
        experiment = {k: found[k] for k in EXPERIMENT_KEYS if k in found}
        if "detector_pixel_mrad" in experiment and "detector_pixel_invA" in experiment:
            del experiment["detector_pixel_invA"]  # the config takes one of the two
        return {
            "path": str(path),
            "format": src.format.value,
            "dataset_path": src.dataset_path,
            "shape": list(src.stored_shape),
            "dtype": str(src.dtype),
            "axis_order": src.axis_order.value,
            "axis_order_source": order_source,
            "detector_transform": src.detector_transform.value,
            "n_frames": src.n_frames,
            "scan_shape": None if scan_shape is None else list(scan_shape),
            "scan_shape_source": _scan_source(src, data) if scan_shape is not None else None,
            "detector_shape": list(src.frame_shape),
            "frames_skipped": data.frame_offset,
            "extra_frames": extra,
            "metadata": found,
            "header": described.get("header") or {},
            "problems": problems,
            "suggested_config": {"experiment": experiment, "data": suggested_data},
        }
