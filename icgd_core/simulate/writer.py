"""Simulations as datasets: the HDF5 writer, in the layout of the shared multislice data
(``/work/shared/data``) that :func:`icgd_core.io.load_dataset` reads back, and the
:class:`icgd_core.io.Dataset` that loading such a file gives, built without the file. Kept
beside the simulator so that the io layer never imports it."""

import dataclasses
import datetime
import json
import os
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from icgd_core.config import DataConfig, DataFormat
from icgd_core.io import Dataset
from icgd_core.io._source import FrameSource
from icgd_core.io.layout import resolve_axis_order
from icgd_core.io.load import load_source
from icgd_core.io.positions import scan_indices
from icgd_core.physics import wavelength_A

if TYPE_CHECKING:
    from icgd_core.simulate import Simulation

__all__ = ["dataset_from_simulation", "write_simulation_h5"]


def _software_version() -> str:
    try:
        return version("icgd")
    except PackageNotFoundError:
        return "unknown"


def write_simulation_h5(sim: "Simulation", path: str | os.PathLike[str]) -> Path:
    """Write ``sim`` in the layout of /work/shared/data (atomically: temporary file + rename).

    Datasets: ``datacube`` float32 ``(Ny, Nx, K, K)`` (detector layout), ``positions_nominal``
    and ``positions_true`` float64 ``(N, 2)`` (y, x) Å, ``scan_index`` int32 ``(N, 2)``,
    ``object_true`` complex64 (attributes ``origin_A``, ``pixel_size_A``), ``probe_true``
    complex64 ``(K, K)``, ``errors/{matrix, line_A, smooth_A, jitter_A}`` (the error field by
    class). Attributes: the experiment, dose, and the error description.
    """
    import h5py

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


def dataset_from_simulation(sim: "Simulation", data: DataConfig | None = None) -> Dataset:
    """The :class:`Dataset` that loading ``sim``'s HDF5 file would give, without the file."""
    data = DataConfig() if data is None else data
    location = f"simulation ({sim.case.value})"
    order = resolve_axis_order(
        tuple(sim.patterns.shape), data.axis_order, None, location=location, path="<simulation>"
    )
    src = FrameSource(
        format=DataFormat.HDF5,
        path="<simulation>",
        location=location,
        array=sim.patterns,
        dataset_path="/datacube",
        axis_order=order,
        detector_transform=data.detector_transform,
        read_positions={
            "/positions_nominal": sim.positions_nominal_A,
            "/positions_true": sim.positions_true_A,
        }.get,
    )
    return load_source(src, data, sim.params.experiment(), None)
