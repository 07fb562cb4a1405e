"""The metadata of a DECTRIS NeXus master (energy from the wavelength, pixel size, camera
length, timing, detector), read from its small datasets without touching a frame."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from icgd_core.config import AxisOrder
from icgd_core.io._hdf5_meta import as_number, small_attr
from icgd_core.io._hdf5_vet import h5py_module, vetted_object
from icgd_core.io.errors import DatasetError

if TYPE_CHECKING:  # h5py ships no type information: these name what is passed, for readers
    import h5py

__all__ = ["declared_scan_shape", "describe_master", "energy_from_wavelength_eV"]

_MAX_SCALAR_VALUES = 64
_HC_EV_A = 12398.419843320026  # h c in eV Å
_MC2_EV = 510998.95000  # electron rest energy in eV
_LENGTH_M = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "micron": 1e-6, "nm": 1e-9}
_WAVELENGTH_A = {"a": 1.0, "å": 1.0, "angstrom": 1.0, "angstroms": 1.0, "nm": 10.0, "m": 1e10,
                 "pm": 0.01}  # fmt: skip
_TIME_S = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9}
_DETECTOR = "/entry/instrument/detector"
_SPECIFIC = f"{_DETECTOR}/detectorSpecific"


class _Link(Protocol):
    @property
    def name(self) -> str: ...

    @property
    def file_name(self) -> str | None: ...


class _DataPart(Protocol):
    """What :func:`describe_master` reads of one data file of the master."""

    @property
    def link(self) -> _Link: ...

    @property
    def n_frames(self) -> int: ...


def _scalar(f: h5py.File, name: str, path: str) -> tuple[object, str | None]:
    """``(value, units)`` of the small dataset at ``name`` of the master (text decoded), or
    ``(None, None)`` when absent or not a setting."""
    h5py = h5py_module()
    try:
        obj = vetted_object(f, name, path)
    except DatasetError:
        raise
    except Exception:  # an unreadable object says nothing
        return None, None
    if not isinstance(obj, h5py.Dataset) or math.prod(obj.shape or ()) > _MAX_SCALAR_VALUES:
        return None, None
    try:
        raw: object = obj[()]
    except Exception:
        return None, None
    value: object = raw
    if isinstance(raw, bytes):
        value = raw.decode("utf-8", "replace")
    elif isinstance(raw, np.ndarray):
        if raw.dtype.kind in "SO":
            texts = [v.decode("utf-8", "replace") if isinstance(v, bytes) else v
                     for v in raw.ravel()]  # fmt: skip
            value = texts[0] if len(texts) == 1 else texts
        else:
            value = raw.item() if raw.size == 1 else raw.tolist()
    elif isinstance(raw, np.generic):
        value = raw.item()
    units = small_attr(obj, "units")
    return value, units if isinstance(units, str) else None


def _in_unit(
    value: object, units: str | None, table: dict[str, float], default: str
) -> float | None:
    number = as_number(value)
    if number is None:
        return None
    factor = table.get(re.sub(r"[\s\[\]_]", "", (units or default).lower()))
    return None if factor is None else number * factor


def energy_from_wavelength_eV(wavelength_A: float) -> float:
    """The electron energy (eV) of the relativistic wavelength ``wavelength_A`` (Å)."""
    pc = _HC_EV_A / wavelength_A
    return math.sqrt(_MC2_EV**2 + pc**2) - _MC2_EV


def _int(f: h5py.File, name: str, path: str) -> int | None:
    value, _ = _scalar(f, name, path)
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return int(value) if math.isfinite(value) and value == int(value) else None


def declared_scan_shape(f: h5py.File, path: str, n_frames: int) -> tuple[int, int] | None:
    """``(ntrigger, nimages)`` when the master declares one trigger per scan row."""
    ntrigger = _int(f, f"{_SPECIFIC}/ntrigger", path)
    nimages = _int(f, f"{_SPECIFIC}/nimages", path)
    if ntrigger and nimages and ntrigger > 1 and nimages > 1 and ntrigger * nimages == n_frames:
        return ntrigger, nimages
    return None


def describe_master(f: h5py.File, path: str, parts: Sequence[_DataPart]) -> dict[str, Any]:
    """What a DECTRIS master says about the acquisition; ``parts``: its data files (each with
    ``link`` and ``n_frames``)."""
    found: dict[str, Any] = {}
    header: dict[str, Any] = {}
    for key, name in (
        ("incident_wavelength", "/entry/instrument/beam/incident_wavelength"),
        ("description", f"{_DETECTOR}/description"),
        ("detector_number", f"{_DETECTOR}/detector_number"),
        ("x_pixel_size", f"{_DETECTOR}/x_pixel_size"),
        ("y_pixel_size", f"{_DETECTOR}/y_pixel_size"),
        ("detector_distance", f"{_DETECTOR}/detector_distance"),
        ("count_time", f"{_DETECTOR}/count_time"),
        ("frame_time", f"{_DETECTOR}/frame_time"),
        ("beam_center_x", f"{_DETECTOR}/beam_center_x"),
        ("beam_center_y", f"{_DETECTOR}/beam_center_y"),
        ("bit_depth_image", f"{_DETECTOR}/bit_depth_image"),
        ("sensor_material", f"{_DETECTOR}/sensor_material"),
        ("sensor_thickness", f"{_DETECTOR}/sensor_thickness"),
        ("x_pixels_in_detector", f"{_SPECIFIC}/x_pixels_in_detector"),
        ("y_pixels_in_detector", f"{_SPECIFIC}/y_pixels_in_detector"),
        ("nimages", f"{_SPECIFIC}/nimages"),
        ("ntrigger", f"{_SPECIFIC}/ntrigger"),
        ("software_version", f"{_SPECIFIC}/software_version"),
    ):
        value, units = _scalar(f, name, path)
        if value is None:
            continue
        header[key] = value if units is None else {"value": value, "units": units}
        if key == "incident_wavelength":
            wavelength = _in_unit(value, units, _WAVELENGTH_A, "angstrom")
            if wavelength is not None and wavelength > 0:
                found["wavelength_A"] = wavelength
                found["energy_eV"] = energy_from_wavelength_eV(wavelength)
        elif key in ("x_pixel_size", "y_pixel_size"):
            size = _in_unit(value, units, _LENGTH_M, "m")
            if size is not None and size > 0:
                found[f"detector_{key}_um"] = size * 1e6
        elif key == "detector_distance":
            distance = _in_unit(value, units, _LENGTH_M, "m")
            if distance is not None and distance > 0:
                found["camera_length_mm"] = distance * 1e3
        elif key in ("count_time", "frame_time"):
            seconds = _in_unit(value, units, _TIME_S, "s")
            if seconds is not None and seconds > 0:
                found[f"{key}_s"] = seconds
        elif key == "description" and isinstance(value, str):
            found["detector"] = value
        elif key in ("x_pixels_in_detector", "y_pixels_in_detector", "bit_depth_image"):
            if isinstance(value, int):
                found[key] = value
        elif key in ("beam_center_x", "beam_center_y"):
            number = _in_unit(value, units, {"pixel": 1.0, "pixels": 1.0, "px": 1.0}, "px")
            if number is not None:
                found[f"{key}_px"] = number
    pixel = found.get("detector_x_pixel_size_um")
    distance = found.get("camera_length_mm")
    if pixel is not None and distance is not None:
        found["detector_pixel_mrad"] = (pixel * 1e-3) / distance * 1e3  # mm / mm → mrad
        header["detector_pixel_mrad_from"] = "x_pixel_size / detector_distance"
    header["data_files"] = [
        {"link": p.link.name, "file": p.link.file_name, "frames": p.n_frames} for p in parts
    ]
    layout = {"order": AxisOrder.FRAMES_FIRST.value, "source": "DECTRIS master: a frame stack"}
    return {"metadata": found, "header": {"dectris": header}, "layout": layout}
