"""HDF5 / EMD files: the frames at a dataset path, positions beside them, and the writer of
simulated datasets in the layout of the shared multislice data."""

import contextlib
import dataclasses
import datetime
import json
import os
import re
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from icgd_core.config import DataConfig, DataFormat
from icgd_core.io._source import FrameSource
from icgd_core.io.errors import DatasetError
from icgd_core.io.positions import scan_indices
from icgd_core.physics import wavelength_A

if TYPE_CHECKING:
    from icgd_core.simulate import Simulation

__all__ = ["HDF5_SIGNATURE", "open_hdf5", "write_simulation_h5"]

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_MAX_LISTED = 20


def _h5py():
    import h5py

    # compression filters (bitshuffle, LZ4, ...) when the ``formats`` extra is installed
    with contextlib.suppress(ImportError):
        import hdf5plugin  # noqa: F401
    return h5py


def _list_datasets(f) -> list[str]:
    h5py = _h5py()
    found: list[str] = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and len(found) < _MAX_LISTED:
            found.append(f"/{name} {tuple(obj.shape)} {obj.dtype}")

    f.visititems(visit)
    return found


def _check_links(f, name: str, path: str) -> None:
    """Refuse paths that leave the file through an external link."""
    h5py = _h5py()
    parts = [p for p in name.split("/") if p]
    for i in range(1, len(parts) + 1):
        sub = "/" + "/".join(parts[:i])
        link = f.get(sub, getlink=True)
        if link is None:
            return
        if isinstance(link, h5py.ExternalLink):
            raise DatasetError(
                f"'{path}': '{sub}' is an external link to '{link.filename}'; data outside the "
                "uploaded file are not read: copy them into the file",
                path=path,
                dataset=name,
            )


def _open_error(path: str, exc: OSError) -> DatasetError:
    text = str(exc)
    size = os.path.getsize(path)
    m = re.search(r"eof = (\d+).*stored_eof = (\d+)", text)
    if m:
        eof, stored = int(m.group(1)), int(m.group(2))
        return DatasetError(
            f"'{path}': truncated HDF5 file: it ends at byte offset {eof} but its superblock "
            f"says {stored} bytes ({stored - eof} bytes missing); re-copy or re-upload it",
            path=path,
        )
    return DatasetError(
        f"'{path}' ({size} bytes) cannot be opened as HDF5: {text}; the file may be corrupt or "
        "truncated (re-copy it), or set data.format if it is not HDF5",
        path=path,
    )


def _positions_reader(f, path: str):
    h5py = _h5py()

    def read(name: str) -> np.ndarray | None:
        _check_links(f, name, path)
        obj = f.get(name)
        if obj is None:
            return None
        if not isinstance(obj, h5py.Dataset):
            raise DatasetError(
                f"'{path}': '{name}' is a group, not a positions dataset", path=path, dataset=name
            )
        return obj[()]

    return read


def open_hdf5(path: str, data: DataConfig) -> FrameSource:
    """The frames at ``data.dataset_path`` of an HDF5/EMD file."""
    h5py = _h5py()
    path = str(path)
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head != HDF5_SIGNATURE and not h5py.is_hdf5(path):
        raise DatasetError(
            f"'{path}' is not an HDF5 file (no HDF5 signature at byte offset 0; it starts with "
            f"{head!r}); set data.format to the file's real format",
            path=path,
        )
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise _open_error(path, exc) from exc
    try:
        name = data.dataset_path
        _check_links(f, name, path)
        obj = f.get(name)
        if obj is None or not isinstance(obj, h5py.Dataset):
            listing = "; ".join(_list_datasets(f)) or "no datasets"
            what = "is a group, not a dataset" if obj is not None else "does not exist"
            raise DatasetError(
                f"'{path}': dataset '{name}' {what}; the file has: {listing}. "
                "Set data.dataset_path to the 4D datacube (or 3D frame stack)",
                path=path,
                dataset=name,
            )
        if obj.is_virtual or obj.external:
            raise DatasetError(
                f"'{path}': dataset '{name}' keeps its data outside the file (virtual or external "
                "storage), which is not read; copy the data into the file (h5repack)",
                path=path,
                dataset=name,
            )
        return FrameSource(
            format=DataFormat.HDF5,
            path=path,
            location=f"'{path}' dataset '{obj.name}'",
            array=obj,
            dataset_path=obj.name,
            read_positions=_positions_reader(f, path),
            close=f.close,
            size_bytes=os.path.getsize(path),
        )
    except BaseException:
        f.close()
        raise


def _software_version() -> str:
    try:
        return version("icgd")
    except PackageNotFoundError:
        return "unknown"


def write_simulation_h5(sim: "Simulation", path: str | os.PathLike) -> Path:
    """Write ``sim`` in the layout of /work/shared/data (atomically: temporary file + rename).

    Datasets: ``datacube`` float32 ``(Ny, Nx, K, K)`` (detector layout), ``positions_nominal``
    and ``positions_true`` float64 ``(N, 2)`` (y, x) Å, ``scan_index`` int32 ``(N, 2)``,
    ``object_true`` complex64 (attributes ``origin_A``, ``pixel_size_A``), ``probe_true``
    complex64 ``(K, K)``, ``errors/{matrix, line_A, smooth_A, jitter_A}`` (the error field by
    class). Attributes: the experiment, dose, and the error description.
    """
    h5py = _h5py()
    path = Path(path)
    p = sim.params
    ny, nx = p.scan_shape
    k = p.detector_px
    diff = sim.positions_true_A - sim.positions_nominal_A
    diff_centred = diff - diff.mean(axis=0)
    electrons = p.electrons_per_position
    attrs = {
        "energy_eV": p.energy_eV,
        "wavelength_A": wavelength_A(p.energy_eV),
        "semiangle_mrad": p.semiangle_mrad,
        "defocus_A": p.defocus_A,
        "C10_A": -p.defocus_A,
        "defocus_convention": "C10 = -defocus_A (the icgd config's convention)",
        "detector_pixel_size_mrad": p.detector_pixel_mrad,
        "detector_pixel_size_invA": p.pixel_invA,
        "detector_shape": np.array([k, k]),
        "detector_center_px": np.array([k // 2, k // 2]),
        "detector_orientation": "detector axes parallel to the scan axes; fftshifted layout",
        "realspace_pixel_size_A": sim.pixel_size_A,
        "probe_window_A": k * sim.pixel_size_A,
        "scan_shape": np.array([ny, nx]),
        "scan_step_A": p.scan_step_A,
        "scan_centre_A": np.asarray(sim.scan_centre_A),
        "scan_order": "row-major: flat index = iy * Nx + ix; axis 1 (ix) is the fast scan axis",
        "positions_units": "Angstrom",
        "positions_columns": "col 0 = y (datacube axis 0, slow), col 1 = x (axis 1, fast)",
        "positions_frame": "nominal raster centred on the scan centre, the origin (0, 0) A",
        "dose_e_per_A2": 0.0 if p.dose_e_per_A2 is None else p.dose_e_per_A2,
        "electrons_per_position": 0.0 if electrons is None else electrons,
        "noise": "none" if electrons is None else "Poisson electron counts",
        "intensity_units": (
            "fraction of the incident probe intensity per pixel (noise-free)"
            if electrons is None
            else "electron counts"
        ),
        "error_case": sim.case.value,
        "description": sim.errors.description(),
        "error_params_json": sim.errors.params_json(),
        "crystal_json": json.dumps(dataclasses.asdict(p.crystal)),
        "rms_nominal_error_A": float(np.sqrt(np.mean(np.sum(diff_centred**2, axis=1)))),
        "rms_nominal_error_note": "RMS |true - nominal| after removing the mean translation",
        "max_nominal_error_A": float(np.max(np.linalg.norm(diff_centred, axis=1))),
        "oversample": p.oversample,
        "simulation": (
            "icgd_core.simulate: analytic Gaussian-column phase object (1H-MoS2-like) sampled at "
            "each true position, single slice, orthonormal FFT of a probe window `oversample` "
            "times finer, the central detector pixels kept"
        ),
        "software_version": _software_version(),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("datacube", data=np.asarray(sim.patterns, dtype=np.float32))
            f.create_dataset("positions_nominal", data=sim.positions_nominal_A)
            f.create_dataset("positions_true", data=sim.positions_true_A)
            f.create_dataset("scan_index", data=scan_indices(p.scan_shape))
            obj = f.create_dataset("object_true", data=sim.object_true)
            obj.attrs["origin_A"] = np.asarray(sim.object_origin_A)
            obj.attrs["pixel_size_A"] = sim.pixel_size_A
            f.create_dataset("probe_true", data=sim.probe_true)
            errs = f.create_group("errors")
            errs.create_dataset("matrix", data=sim.errors.matrix)
            errs.create_dataset("line_A", data=sim.errors.line_A)
            errs.create_dataset("smooth_A", data=sim.errors.smooth_A)
            errs.create_dataset("jitter_A", data=sim.errors.jitter_A)
            for key, value in attrs.items():
                f.attrs[key] = value
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
