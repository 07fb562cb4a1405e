"""Dataset I/O errors: every bad input gets a clear error naming the thing and the fix."""

import h5py
import numpy as np
import pytest
import zarr
from _io_kit import EXPERIMENT, K, frame_stack
from test_io_formats_merlin import mib_bytes

import icgd_core.io.load as load_module
from icgd_core.config import DataConfig, DataFormat
from icgd_core.io import (
    DatasetError,
    check_values,
    load_dataset,
    probe_file,
)
from icgd_core.simulate import ErrorCase
from icgd_core.simulate.writer import write_simulation_h5


# ---- errors: every one names the thing and the fix --------------------------------------------
def _error(path, data=None, experiment=EXPERIMENT):
    with pytest.raises(DatasetError) as exc:
        load_dataset(path, data or DataConfig(), experiment)
    return str(exc.value)


def test_missing_and_empty_files(tmp_path):
    assert "no such file" in _error(tmp_path / "nope.h5")
    with pytest.raises(DatasetError, match="no such file"):
        probe_file(tmp_path / "nope.h5", DataConfig())
    (tmp_path / "empty.h5").write_bytes(b"")
    assert "empty (0 bytes)" in _error(tmp_path / "empty.h5")
    (tmp_path / "junk.h5").write_bytes(b"hello world, not a dataset")
    message = _error(tmp_path / "junk.h5")
    assert "hdf5" in message
    assert "signature is missing" in message
    (tmp_path / "dir").mkdir()
    assert "no zarr.json" in _error(tmp_path / "dir")


def test_truncated_hdf5_names_the_byte_offsets(sim, tmp_path):
    path = write_simulation_h5(sim, tmp_path / "sim.h5")
    full = path.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(full[: len(full) // 2])
    message = _error(cut)
    assert "truncated HDF5" in message
    assert f"byte offset {len(full) // 2}" in message
    assert str(len(full)) in message


def test_truncated_npy_names_the_byte_offset(sim, tmp_path):
    path = tmp_path / "cube.npy"
    np.save(path, np.asarray(sim.patterns))
    full = path.read_bytes()
    path.write_bytes(full[:100_000])
    message = _error(path)
    assert "truncated .npy" in message
    assert "ends at byte offset 100000" in message
    assert f"should be {len(full)} bytes" in message
    path.write_bytes(full[:20])
    assert "header" in _error(path)


def test_truncated_and_corrupt_mib_name_frame_and_offset(counts, tmp_path):
    frames = frame_stack(counts)[:8]
    raw = mib_bytes(frames)
    record = 384 + K * K * 2
    path = tmp_path / "cut.mib"
    path.write_bytes(raw[: 5 * record + 1000])
    message = _error(path, DataConfig(scan_shape=(2, 4)))
    assert "truncated" in message
    assert f"frame 5, which starts at byte offset {5 * record}" in message
    corrupt = bytearray(raw)
    corrupt[3 * record : 3 * record + 4] = b"XXXX"
    path.write_bytes(bytes(corrupt))
    message = _error(path, DataConfig(scan_shape=(2, 4)))
    assert f"frame 3 (byte offset {3 * record})" in message
    other = bytearray(raw)
    other[6 * record : 6 * record + 384] = mib_bytes(frames[:1], depth="U16")[:384].replace(
        b",0048,0048,", b",0048,0047,"
    )
    path.write_bytes(bytes(other))
    assert "frame 6" in _error(path, DataConfig(scan_shape=(2, 4)))


def test_mib_unknown_depths_and_raw_frames_of_the_wrong_size_are_refused(tmp_path):
    frames = np.ones((2, 16, 16), dtype=np.uint16)
    path = tmp_path / "raw.mib"
    path.write_bytes(mib_bytes(frames, depth="R64"))  # 12-bit raw frames take 2 bytes a pixel
    message = _error(path, DataConfig(scan_shape=(1, 2)))
    assert "R64" in message
    assert "truncated or mixed" in message
    path.write_bytes(mib_bytes(frames, depth="U01"))
    assert "U01" in _error(path, DataConfig(scan_shape=(1, 2)))
    path.write_bytes(mib_bytes(frames, width=60000, height=60000))
    assert "truncated or mixed" in _error(path, DataConfig(scan_shape=(1, 2)))
    with pytest.raises(DatasetError, match="positions"):
        probe_file(path, DataConfig(positions_path="p"))


def test_missing_dataset_lists_what_exists(sim, tmp_path):
    path = write_simulation_h5(sim, tmp_path / "sim.h5")
    message = _error(path, DataConfig(dataset_path="/data/cube"))
    assert "'/data/cube' does not exist" in message
    assert "/datacube (16, 16, 48, 48) float32" in message
    assert "/positions_true (256, 2) float64" in message
    assert "is a group" in _error(path, DataConfig(dataset_path="errors"))
    store = tmp_path / "g.zarr"
    zarr.create_group(store=str(store)).create_array("frames", data=np.zeros((4, 8, 8)))
    message = _error(store, DataConfig(scan_shape=(2, 2)))
    assert "'datacube' does not exist" in message
    assert "frames (4, 8, 8)" in message


def test_missing_or_bad_positions(sim, tmp_path):
    path = write_simulation_h5(sim, tmp_path / "sim.h5")
    assert "positions_path 'pos'" in _error(path, DataConfig(positions_path="pos"))
    with h5py.File(path, "a") as f:
        f["bad"] = np.zeros((255, 2))
        f["nan"] = np.full((256, 2), np.nan)
    assert "shape (255, 2); need (256, 2)" in _error(path, DataConfig(positions_path="bad"))
    assert "non-finite" in _error(path, DataConfig(positions_path="nan"))
    npy = tmp_path / "cube.npy"
    np.save(npy, np.asarray(sim.patterns))
    assert "one array" in _error(npy, DataConfig(positions_path="positions_nominal"))


@pytest.mark.parametrize(
    ("array", "expected"),
    [
        (np.zeros((64, 64), np.float32), "rank 2"),
        (np.zeros((2, 2, 2, 16, 16), np.float32), "rank 5"),
        (np.zeros((4, 16, 16), np.complex64), "dtype complex64"),
        (np.zeros((4, 2, 2), np.float32), "2×2 pixels are out of range"),
    ],
)
def test_wrong_rank_dtype_and_absurd_detectors(tmp_path, array, expected):
    path = tmp_path / "bad.npy"
    np.save(path, array)
    assert expected in _error(path, DataConfig(scan_shape=(2, 2)))
    h5 = tmp_path / "bad.h5"
    with h5py.File(h5, "w") as f:
        f["datacube"] = array
    assert expected in _error(h5, DataConfig(scan_shape=(2, 2)))


def test_absurd_frame_counts_and_sizes(sim, tmp_path, monkeypatch):
    path = tmp_path / "huge.h5"
    with h5py.File(path, "w") as f:  # chunked and never written: the file stays small
        f.create_dataset("datacube", shape=(2**27, 16, 16), dtype="f4", chunks=(1, 16, 16))
        f.create_dataset("big", shape=(2**18, 256, 64, 64), dtype="f4", chunks=(1, 1, 64, 64))
    assert "claims 134217728 frames" in _error(path, DataConfig(scan_shape=(2**13, 2**14)))
    message = _error(path, DataConfig(dataset_path="big"))
    assert "67108864 of 67108864 chunks were never written" in message
    assert "declares 1024.0 GiB but stores 0 bytes" in message
    # a dataset larger than the machine: the loader's own estimate, patterns plus one block
    cube = write_simulation_h5(sim, tmp_path / "sim.h5")
    need = probe_file(cube, DataConfig()).load_bytes
    monkeypatch.setattr(load_module, "physical_memory_bytes", lambda: need - 1)
    message = _error(cube)
    assert f"loading needs {need / 2**30:.1f} GiB (256 patterns of 48×48 float32" in message
    assert "detector_bin" in message
    monkeypatch.setattr(load_module, "physical_memory_bytes", lambda: need)
    load_dataset(cube, DataConfig(), EXPERIMENT)


def test_nan_inf_and_empty_patterns(counts, tmp_path):
    cube = np.array(counts.patterns)  # Poisson counts, ~9000 per pattern
    path = tmp_path / "cube.npy"
    cube[2, 5, 10, 10] = np.inf
    cube[7, 1, 0, 0:4] = np.nan
    np.save(path, cube)
    message = _error(path)
    assert "5 non-finite values (NaN or Inf) in 2 of 256 patterns" in message
    assert "file frame 37 (scan iy=2, ix=5)" in message
    cube = np.array(counts.patterns)
    cube[3, 4] = 0.0
    np.save(path, cube)
    message = _error(path)
    assert "1 of 256 patterns are entirely zero" in message
    assert "file frame 52 (scan iy=3, ix=4)" in message
    assert "frame_offset" in message
    np.save(path, np.zeros_like(cube))
    assert "every pattern is zero" in _error(path)


def test_check_values_streams_a_frame_stack_without_a_scan_shape(counts, tmp_path):
    """The upload check: the loader's value rules, frames counted as stored, none kept."""
    k = counts.patterns.shape[-1]
    stack = np.array(counts.patterns).reshape(-1, k, k)  # 3D: no scan shape known
    path = tmp_path / "stack.npy"
    np.save(path, stack)
    check_values(path, DataConfig())  # clean: no error
    stack[37, 10, 10] = np.nan
    np.save(path, stack)
    with pytest.raises(DatasetError, match=r"1 non-finite values .* the first is file frame 37"):
        check_values(path, DataConfig())
    stack[37] = 0.0
    np.save(path, stack)
    with pytest.raises(DatasetError, match=r"1 of 256 patterns are entirely zero"):
        check_values(path, DataConfig())
    np.save(path, np.zeros_like(stack))
    with pytest.raises(DatasetError, match="every pattern is zero"):
        check_values(path, DataConfig())


def test_an_empty_pattern_is_kept_at_very_low_dose(make_simulation, tmp_path):
    low = np.array(make_simulation(ErrorCase.NONE, scan_shape=(4, 4), dose=50.0).patterns)
    low[0, 0] = 0.0  # 4.5 electrons per position: an empty pattern is plausible
    path = tmp_path / "low.npy"
    np.save(path, low)
    ds = load_dataset(path, DataConfig(), EXPERIMENT)
    assert ds.patterns[0].sum() == 0


def test_scan_shape_mismatch_suggests_shapes_and_offset(sim, tmp_path):
    path = tmp_path / "stack.npy"
    frames = frame_stack(sim)
    np.save(path, frames)
    message = _error(path, DataConfig(scan_shape=(15, 16)))
    assert "needs 240 frames but the file has 256" in message
    assert "16×16" in message
    assert "8×32" in message
    assert "data.frame_offset = 16" in message
    assert "set data.scan_shape" in _error(path)
    assert probe_file(path, DataConfig()).scan_shape is None
    np.save(path, np.concatenate([frames[:6], frames]))
    assert "data.frame_offset = 6" in _error(path, DataConfig(scan_shape=(16, 16)))
    cube = tmp_path / "cube.npy"
    np.save(cube, np.asarray(sim.patterns))
    assert "needs 240 frames" in _error(cube, DataConfig(scan_shape=(16, 15)))


def test_impossible_offsets_crops_and_bins(sim, tmp_path):
    path = tmp_path / "cube.npy"
    np.save(path, np.asarray(sim.patterns))
    assert "skips every one" in _error(path, DataConfig(frame_offset=256))
    assert "leaves no columns" in _error(path, DataConfig(flyback_columns=16))
    assert "larger than the 48×48" in _error(path, DataConfig(detector_crop_px=64))
    assert "does not divide" in _error(path, DataConfig(detector_bin=5))


def test_hdf5_data_outside_the_file_is_refused(sim, tmp_path):
    target = write_simulation_h5(sim, tmp_path / "sim.h5")
    linked = tmp_path / "linked.h5"
    with h5py.File(linked, "w") as f:
        f["datacube"] = h5py.ExternalLink(str(target), "/datacube")
    assert "external link" in _error(linked)
    raw = tmp_path / "raw.bin"
    np.asarray(sim.patterns).tofile(raw)
    external = tmp_path / "external.h5"
    with h5py.File(external, "w") as f:
        f.create_dataset(
            "datacube",
            shape=(16, 16, K, K),
            dtype="f4",
            external=[(str(raw), 0, h5py.h5f.UNLIMITED)],
        )
    assert "outside the uploaded file" in _error(external)


def test_corrupt_zarr_chunk_names_the_frames(sim, tmp_path):
    store = tmp_path / "c.zarr"
    arr = zarr.create_array(store=str(store), shape=(256, K, K), chunks=(64, K, K), dtype="f4")
    arr[...] = frame_stack(sim)
    chunk = next(p for p in (store / "c").rglob("*") if p.is_file())
    chunk.write_bytes(chunk.read_bytes()[:100])
    message = _error(store, DataConfig(scan_shape=(16, 16)))
    assert "cannot read frames" in message
    assert "re-copy" in message


def test_explicit_format_mismatch_is_named(sim, tmp_path):
    path = tmp_path / "cube.npy"
    np.save(path, np.asarray(sim.patterns))
    assert "not an HDF5 file" in _error(path, DataConfig(format=DataFormat.HDF5))
    assert "not a Merlin" in _error(path, DataConfig(format=DataFormat.MIB, scan_shape=(16, 16)))
    assert "is a directory" in _error(tmp_path, DataConfig(format=DataFormat.NPY))
