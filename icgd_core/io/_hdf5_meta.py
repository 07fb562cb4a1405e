"""What an HDF5/EMD file's metadata say, read without touching the frames: the axis order
(Velox JSON, EMD 1.0 ``dimN``, HDF5 dimension labels) and the acquisition settings."""

from __future__ import annotations

import json
import math
import re
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from icgd_core.config import AxisOrder
from icgd_core.io._attrs import ATTR_ALIASES, TEXT_ATTRS
from icgd_core.io._hdf5_vet import h5py_module, vetted_object
from icgd_core.io.layout import (
    LayoutHint,
    classify_axis,
    hint_from_axis_names,
)

if TYPE_CHECKING:  # h5py ships no type information: these name what is passed, for readers
    import h5py

_Dim = tuple[str | None, str | None, npt.NDArray[np.float64] | None]
"""``(name, units, coordinates)`` of one EMD 1.0 ``dimN``."""

__all__ = ["as_number", "describe_hdf5", "layout_hint", "small_attr"]

_MAX_ATTR_VALUES = 64  # attributes with more values are arrays, not settings
_MAX_METADATA_BYTES = 1 << 20  # a Velox metadata JSON is some 10–100 kB
_MAX_DIM_VALUES = 1 << 16
_VELOX_DATA = re.compile(r"^/Data/Image/[^/]+/Data$")
_LENGTH_A = {"a": 1.0, "å": 1.0, "angstrom": 1.0, "nm": 10.0, "pm": 0.01, "um": 1e4, "µm": 1e4,
             "m": 1e10}  # fmt: skip
_INV_LENGTH_INVA = {"1/a": 1.0, "1/å": 1.0, "a^-1": 1.0, "1/nm": 0.1, "nm^-1": 0.1,
                    "1/m": 1e-10, "1/pm": 100.0}  # fmt: skip


def small_attr(obj: h5py.Group | h5py.Dataset, name: str) -> object:
    """Attribute ``name`` of ``obj`` when present and small (a setting, not an array), as a
    Python value (text decoded); none otherwise."""
    try:
        if name not in obj.attrs:
            return None
        if math.prod(obj.attrs.get_id(name).shape or ()) > _MAX_ATTR_VALUES:
            return None
        value: object = obj.attrs[name]
    except Exception:  # an unreadable attribute (odd type, corrupt heap) says nothing
        return None
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SO":
            value = np.array([v.decode("utf-8", "replace") if isinstance(v, bytes) else v
                              for v in value.ravel()])  # fmt: skip
        return value.item() if value.size == 1 else value.tolist()
    return value.item() if isinstance(value, np.generic) else value


def _text(value: object) -> str | None:
    if isinstance(value, list) and len(value) == 1:
        value = value[0]
    return value if isinstance(value, str) else None


def _velox_metadata(f: h5py.File, obj: h5py.Dataset, path: str) -> dict[str, Any] | None:
    """The JSON of a Velox ``/Data/Image/<id>/Metadata`` (first frame's column), or none."""
    if not _VELOX_DATA.match(obj.name or ""):
        return None
    h5py = h5py_module()
    meta = vetted_object(f, obj.name.rsplit("/", 1)[0] + "/Metadata", path)
    if not isinstance(meta, h5py.Dataset) or meta.ndim != 2 or meta.dtype.kind not in "ui":
        return None
    if meta.dtype.itemsize != 1 or meta.shape[0] > _MAX_METADATA_BYTES or meta.shape[1] < 1:
        return None
    raw = np.asarray(meta[:, 0], dtype=np.uint8).tobytes().rstrip(b"\0")
    try:
        parsed = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return None
    return parsed if isinstance(parsed, dict) else None


def _emd_dims(f: h5py.File, obj: h5py.Dataset, path: str) -> list[_Dim] | None:
    """``[(name, units, coordinates | None)]`` of an EMD 1.0 group's ``dim1..dimN`` (the group
    holding the dataset has ``emd_group_type = 1``), or none when it is no EMD group."""
    h5py = h5py_module()
    parent_name = obj.name.rsplit("/", 1)[0] or "/"
    parent = vetted_object(f, parent_name, path)
    if parent is None or small_attr(parent, "emd_group_type") != 1:
        return None
    dims: list[_Dim] = []
    for k in range(1, obj.ndim + 1):
        dim = vetted_object(f, f"{parent_name.rstrip('/')}/dim{k}", path)
        if not isinstance(dim, h5py.Dataset):
            dims.append((None, None, None))
            continue
        coords = None
        if dim.ndim == 1 and dim.dtype.kind in "uif" and dim.size <= _MAX_DIM_VALUES:
            coords = np.asarray(dim[()], dtype=np.float64)
        dims.append((_text(small_attr(dim, "name")), _text(small_attr(dim, "units")), coords))
    return dims


def layout_hint(f: h5py.File, obj: h5py.Dataset, path: str) -> LayoutHint | None:
    """What the file's metadata says about the axis order of ``obj``: Velox EMD (frames last),
    EMD 1.0 ``dimN`` names and units, or HDF5 dimension labels; none when nothing."""
    shape = tuple(int(n) for n in obj.shape)
    if len(shape) not in (3, 4):
        return None
    velox = _velox_metadata(f, obj, path)
    if velox is not None and len(shape) == 3:
        size = (velox.get("BinaryResult") or {}).get("ImageSize") or {}
        try:
            width, height = int(size["width"]), int(size["height"])
        except (KeyError, TypeError, ValueError):
            return LayoutHint(AxisOrder.FRAMES_LAST, "Velox EMD layout")
        if (height, width) != shape[:2]:
            return LayoutHint(
                None,
                "Velox metadata",
                f"Velox metadata give frames of {height}×{width} pixels, which fits no reading "
                f"of shape {shape}",
            )
        return LayoutHint(AxisOrder.FRAMES_LAST, "Velox metadata (BinaryResult.ImageSize)")
    dims = _emd_dims(f, obj, path)
    if dims is not None:
        for k, (_, _, coords) in enumerate(dims):
            if coords is not None and coords.size not in (1, shape[k]):
                return LayoutHint(
                    None,
                    "EMD 1.0 dims",
                    f"EMD dim{k + 1} has {coords.size} values but axis {k} has {shape[k]}",
                )
        classes = [classify_axis(name, units) for name, units, _ in dims]
        hint = hint_from_axis_names(shape, classes, f"EMD 1.0 dim1..dim{len(shape)}")
        if hint is not None:
            return hint
    try:
        labels = [obj.dims[k].label for k in range(len(shape))]
    except Exception:  # no or unreadable dimension labels
        labels = []
    if any(labels):
        return hint_from_axis_names(
            shape, [classify_axis(label) for label in labels], "HDF5 dimension labels"
        )
    return None


def as_number(value: object) -> float | None:
    if isinstance(value, list) and len(value) == 1:
        value = value[0]
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _unit_factor(units: str | None, table: dict[str, float]) -> float | None:
    u = re.sub(r"[\s\[\]_]", "", (units or "").lower())
    return table.get(u)


def describe_hdf5(
    f: h5py.File, obj: h5py.Dataset, path: str, hint: LayoutHint | None
) -> dict[str, Any]:
    """The acquisition metadata an HDF5/EMD file carries (attributes of the root, the
    dataset's group and the dataset; Velox JSON; EMD dims), read without touching the frames."""
    h5py = h5py_module()
    found: dict[str, Any] = {}
    header: dict[str, Any] = {}
    parent = vetted_object(f, obj.name.rsplit("/", 1)[0] or "/", path)
    for holder in (f, parent, obj):
        if not isinstance(holder, h5py.Group | h5py.Dataset):
            continue
        for name, (key, factor) in ATTR_ALIASES.items():
            value = as_number(small_attr(holder, name))
            if value is not None:
                found[key] = value * factor
        for name, key in TEXT_ATTRS.items():
            text = _text(small_attr(holder, name))
            if text:
                found[key] = text
    velox = _velox_metadata(f, obj, path)
    if velox is not None:
        optics = velox.get("Optics") or {}
        binary = velox.get("BinaryResult") or {}
        for key, source, factor in (
            ("energy_eV", optics.get("AccelerationVoltage"), 1.0),
            ("camera_length_mm", optics.get("CameraLength"), 1e3),
            ("semiangle_mrad", optics.get("BeamConvergence"), 1e3),
        ):
            value = as_number(source)
            if value is not None:
                found[key] = value * factor
        pixel = as_number((binary.get("PixelSize") or {}).get("width"))
        unit = binary.get("PixelUnitX")
        inv = _unit_factor(unit, _INV_LENGTH_INVA)
        if pixel is not None and inv is not None:
            found["detector_pixel_invA"] = pixel * inv
        if isinstance(binary.get("Detector"), str):
            found["detector"] = binary["Detector"]
        header["velox"] = {"Optics": optics, "BinaryResult": binary}
    dims = _emd_dims(f, obj, path)
    if dims is not None:
        header["emd_dims"] = [{"name": n, "units": u} for n, u, _ in dims]
        classes = [classify_axis(n, u) for n, u, _ in dims]
        for (_, units, coords), cls in zip(dims, classes, strict=True):
            if coords is None or coords.size < 2:
                continue
            step = float(np.mean(np.diff(coords)))
            length = _unit_factor(units, _LENGTH_A)
            inv = _unit_factor(units, _INV_LENGTH_INVA)
            u = re.sub(r"[\s\[\]_]", "", (units or "").lower())
            if cls == "scan" and length is not None:
                found.setdefault("scan_step_A", abs(step) * length)
            elif cls == "det" and u == "mrad":
                found.setdefault("detector_pixel_mrad", abs(step))
            elif cls == "det" and inv is not None:
                found.setdefault("detector_pixel_invA", abs(step) * inv)
    layout = None
    if hint is not None:
        layout = {"order": None if hint.order is None else hint.order.value, "source": hint.source}
    return {"metadata": found, "header": header, "layout": layout}
