"""A binned or cropped load reads only what it keeps: no full-size float32 stack on the way.

The loader reads a block of scan rows at a time and stores each block cropped and binned, so its
peak allocation (``tracemalloc``, which sees NumPy's buffers) is the kept patterns plus one
block, the figure :func:`icgd_core.io.probe_file.load_bytes` reports. The file here is chosen so
that this figure is below the float32 stack of the uncropped, unbinned frames: an
implementation that converted the whole file before cropping or binning would allocate at least
that stack and fail both bounds.
"""

import tracemalloc
from pathlib import Path

import h5py
import numpy as np
import pytest
from _io_kit import EXPERIMENT
from test_io_formats_merlin import write_mib

from icgd_core.config import DataConfig
from icgd_core.io import load_dataset
from icgd_core.io.probe_file import load_bytes, open_source, plan_scan

SCAN = (32, 32)
K = 128  # detector side; the uint16 file holds 32 MiB, its float32 stack 64 MiB


def _frames() -> np.ndarray:
    """Random counts with a bright centre: a crop or bin in the wrong place changes the values."""
    rng = np.random.default_rng(11)
    n = SCAN[0] * SCAN[1]
    frames = rng.integers(0, 50, size=(n, K, K), dtype=np.uint16)
    frames[:, K // 2 - 4 : K // 2 + 4, K // 2 - 4 : K // 2 + 4] += 200  # a bright centre
    return frames


def _write(fmt: str, folder: Path, frames: np.ndarray) -> tuple[Path, dict]:
    cube = frames.reshape(*SCAN, K, K)
    if fmt == "npy":
        path = folder / "d.npy"
        np.save(path, cube)
        return path, {}
    if fmt == "mib":
        return write_mib(folder / "d.mib", frames), {"scan_shape": SCAN}
    path = folder / "d.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("datacube", data=cube, chunks=(1, 8, K, K))
    return path, {"dataset_path": "/datacube"}


def _expected(frames: np.ndarray, crop: int | None, b: int) -> np.ndarray:
    """The loader's result computed the plain way: crop, bin (sum), ifftshift."""
    kept = frames.astype(np.float32)
    if crop is not None:
        c0 = K // 2 - crop // 2
        kept = kept[:, c0 : c0 + crop, c0 : c0 + crop]
    n, ky, kx = kept.shape
    kept = kept.reshape(n, ky // b, b, kx // b, b).sum(axis=(2, 4))
    return np.fft.ifftshift(kept, axes=(-2, -1))


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return _frames()


@pytest.mark.parametrize(
    ("fmt", "crop", "b"),
    [("npy", None, 4), ("npy", 64, 1), ("npy", 96, 2), ("mib", 96, 2), ("hdf5", 96, 2)],
)
def test_cropped_binned_load_allocates_no_full_size_stack(fmt, crop, b, frames, tmp_path):
    path, options = _write(fmt, tmp_path, frames)
    data = DataConfig(detector_crop_px=crop, detector_bin=b, **options)
    with open_source(path, data) as src:
        figure = load_bytes(src, plan_scan(src, data, require_scan=True))
    full_stack = frames.size * 4  # what a full-size float32 intermediate alone would take
    assert figure < 0.8 * full_stack  # so the bound below can tell one
    tracemalloc.start()
    try:
        dataset = load_dataset(path, data, EXPERIMENT, single_use=True)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    np.testing.assert_array_equal(dataset.patterns, _expected(frames, crop, b))
    assert peak <= figure + (2 << 20)  # the loader's own figure, and 2 MiB of small objects
    assert peak < full_stack
