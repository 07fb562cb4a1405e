"""Dataset I/O: round trips for every format and the load options (the errors for bad input:
test_io_errors.py)."""

import json
import tracemalloc

import h5py
import numpy as np
import pytest
import zarr
from _io_kit import EXPERIMENT, K, detector_layout, frame_stack
from test_io_formats_merlin import mib_bytes

import icgd_core.io.load as load_module
from icgd_core.config import DataConfig, DataFormat
from icgd_core.io import (
    DatasetError,
    check_values,
    detect_format,
    load_dataset,
    probe_file,
    raster_positions,
)
from icgd_core.io.mib import parse_mib_header
from icgd_core.physics import real_space_pixel_A
from icgd_core.simulate import ErrorCase, SimulationParams, simulate
from icgd_core.simulate.writer import dataset_from_simulation, write_simulation_h5


# ---- round trips ------------------------------------------------------------------------------
def test_hdf5_round_trip_of_a_simulation(sim, tmp_path):
    path = write_simulation_h5(sim, tmp_path / "sim.h5")
    ds = load_dataset(path, DataConfig(), sim.params.experiment())
    assert ds.patterns.shape == (256, K, K)
    assert ds.patterns.dtype == np.float32
    np.testing.assert_array_equal(detector_layout(ds), frame_stack(sim))
    # ifftshifted once: the zero frequency of the detector's (K//2, K//2) is now at (0, 0)
    np.testing.assert_array_equal(ds.patterns[:, 0, 0], frame_stack(sim)[:, K // 2, K // 2])
    np.testing.assert_allclose(ds.positions_nominal_A, sim.positions_nominal_A, atol=1e-12)
    np.testing.assert_array_equal(ds.positions_true_A, sim.positions_true_A)
    assert ds.scan_shape == (16, 16)
    assert ds.pixel_size_A == pytest.approx(sim.pixel_size_A)
    with h5py.File(path, "r") as f:
        assert f.attrs["error_case"] == "compress"
        assert json.loads(f.attrs["error_params_json"])["compression"] == 0.05
        np.testing.assert_array_equal(f["scan_index"][17], [1, 1])
        np.testing.assert_array_equal(f["object_true"][()], sim.object_true)
    assert not ds.patterns.flags.writeable
    via_memory = dataset_from_simulation(sim)
    np.testing.assert_array_equal(via_memory.patterns, ds.patterns)
    np.testing.assert_array_equal(via_memory.positions_true_A, ds.positions_true_A)


def test_hdf5_positions_from_the_file(sim, tmp_path):
    path = write_simulation_h5(sim, tmp_path / "sim.h5")
    ds = load_dataset(path, DataConfig(positions_path="positions_true"), EXPERIMENT)
    np.testing.assert_array_equal(ds.positions_nominal_A, sim.positions_true_A)


def test_scan_rotation_rotates_the_raster(make_simulation, tmp_path):
    rot = make_simulation(ErrorCase.ROTATION)
    path = write_simulation_h5(rot, tmp_path / "rot.h5")
    experiment = EXPERIMENT.model_copy(update={"scan_rotation_deg": 2.0})
    ds = load_dataset(path, DataConfig(), experiment)
    np.testing.assert_allclose(ds.positions_nominal_A, rot.positions_true_A, atol=1e-12)


@pytest.mark.parametrize("order", ["C", "F"])
def test_npy_round_trip_4d(sim, tmp_path, order):
    path = tmp_path / "cube.npy"
    np.save(path, np.asarray(np.asarray(sim.patterns), order=order))
    info = probe_file(path, DataConfig())
    assert (info.format, info.shape, info.scan_shape) == ("npy", (16, 16, K, K), (16, 16))
    ds = load_dataset(path, DataConfig(), EXPERIMENT)
    np.testing.assert_array_equal(detector_layout(ds), frame_stack(sim))
    np.testing.assert_allclose(ds.positions_nominal_A, raster_positions((16, 16), 0.3))
    assert ds.positions_true_A is None


def test_npy_frame_stack_with_offset_flyback_crop_and_bin(counts, tmp_path):
    frames = frame_stack(counts).astype(np.uint16)  # 256 frames, 16 rows of 16
    # 3 leading trigger frames, and 2 fly-back frames at the end of every row
    rows = frames.reshape(16, 16, K, K)
    flyback = np.concatenate([rows, rows[:, :2]], axis=1).reshape(-1, K, K)
    stack = np.concatenate([np.full((3, K, K), 7, np.uint16), flyback])
    path = tmp_path / "stack.npy"
    np.save(path, stack)
    data = DataConfig(
        scan_shape=(16, 18), frame_offset=3, flyback_columns=2, detector_crop_px=32, detector_bin=2
    )
    info = probe_file(path, data)
    assert info.scan_shape == (16, 16)
    assert info.pattern_shape == (16, 16)
    ds = load_dataset(path, data, EXPERIMENT)
    cropped = frames[:, K // 2 - 16 : K // 2 + 16, K // 2 - 16 : K // 2 + 16].astype(np.float64)
    binned = cropped.reshape(256, 16, 2, 16, 2).sum(axis=(2, 4))
    np.testing.assert_array_equal(detector_layout(ds), binned)
    assert ds.scan_shape == (16, 16)
    np.testing.assert_allclose(ds.positions_nominal_A, raster_positions((16, 16), 0.3))
    # binning b doubles the detector pixel: dx = 1 / (K_binned · b Δk)
    assert ds.pixel_size_A == pytest.approx(real_space_pixel_A(16, EXPERIMENT.pixel_invA * 2))


def test_zarr_group_and_array_round_trip(sim, tmp_path):
    store = tmp_path / "group.zarr"
    group = zarr.create_group(store=str(store))
    group.create_array("scan/datacube", data=np.asarray(sim.patterns), chunks=(4, 16, K, K))
    group.create_array("scan/positions_nominal", data=np.asarray(sim.positions_nominal_A))
    group.create_array("scan/positions_true", data=np.asarray(sim.positions_true_A))
    data = DataConfig(dataset_path="scan/datacube", positions_path="scan/positions_nominal")
    assert detect_format(store) is DataFormat.ZARR
    info = probe_file(store, data)
    assert (info.format, info.positions_in_file, info.true_positions_in_file) == (
        "zarr",
        True,
        True,
    )
    ds = load_dataset(store, data, EXPERIMENT)
    np.testing.assert_array_equal(detector_layout(ds), frame_stack(sim))
    np.testing.assert_array_equal(ds.positions_true_A, sim.positions_true_A)

    array_store = tmp_path / "array.zarr"
    arr = zarr.create_array(
        store=str(array_store), shape=(256, K, K), chunks=(32, K, K), dtype="float32"
    )
    arr[...] = frame_stack(sim)
    ds = load_dataset(array_store, DataConfig(scan_shape=(16, 16)), EXPERIMENT)
    np.testing.assert_array_equal(detector_layout(ds), frame_stack(sim))


@pytest.mark.parametrize(("depth", "pad"), [("U16", b"\x00"), ("U08", b" "), ("U32", b"\x00")])
def test_mib_round_trip(counts, tmp_path, depth, pad):
    frames = frame_stack(counts)
    if depth == "U08":
        frames = np.minimum(frames, 255)
    path = tmp_path / "scan.mib"
    path.write_bytes(mib_bytes(frames, depth=depth, pad=pad))
    assert detect_format(path) is DataFormat.MIB
    info = probe_file(path, DataConfig(scan_shape=(16, 16)))
    assert (info.format, info.n_frames, info.detector_shape) == ("mib", 256, (K, K))
    ds = load_dataset(path, DataConfig(scan_shape=(16, 16)), EXPERIMENT)
    np.testing.assert_array_equal(detector_layout(ds), frames)


def test_mib_quad_header_and_non_square_frames(tmp_path):
    frames = np.arange(4 * 16 * 24, dtype=np.uint16).reshape(4, 16, 24) + 1
    path = tmp_path / "quad.mib"
    path.write_bytes(mib_bytes(frames, header_bytes=768))
    header = parse_mib_header(path.read_bytes()[:768])
    assert (header.header_bytes, header.width, header.height) == (768, 24, 16)
    info = probe_file(path, DataConfig(scan_shape=(2, 2)))
    assert info.detector_shape == (16, 24)
    with pytest.raises(DatasetError, match="detector_crop_px"):
        load_dataset(path, DataConfig(scan_shape=(2, 2)), EXPERIMENT)
    ds = load_dataset(path, DataConfig(scan_shape=(2, 2), detector_crop_px=16), EXPERIMENT)
    np.testing.assert_array_equal(detector_layout(ds), frames[:, :, 4:20])


def test_chunked_pass_matches_and_reports_across_chunks(sim, tmp_path, monkeypatch):
    path = tmp_path / "cube.npy"
    cube = np.array(sim.patterns)
    np.save(path, cube)
    monkeypatch.setattr(load_module, "_CHUNK_BYTES", 1)  # one scan row per chunk
    ds = load_dataset(path, DataConfig(), EXPERIMENT)
    np.testing.assert_array_equal(detector_layout(ds), frame_stack(sim))
    cube[9, 3, 5, 5] = np.nan
    cube[12, 0, 1, 1] = np.inf
    cube[9, 4, 0, 0] = np.nan
    np.save(path, cube)
    with pytest.raises(DatasetError) as exc:
        load_dataset(path, DataConfig(), EXPERIMENT)
    message = str(exc.value)
    assert "3 non-finite values" in message
    assert "in 3 of 256 patterns" in message
    assert "file frame 147 (scan iy=9, ix=3)" in message


# ---- the shared multislice data ---------------------------------------------------------------
def test_shared_dataset_loads_with_its_positions(shared_mixture_path):
    info = probe_file(shared_mixture_path, DataConfig())
    assert (info.n_frames, info.scan_shape, info.detector_shape) == (1024, (32, 32), (64, 64))
    assert info.positions_in_file
    assert info.true_positions_in_file
    json.dumps(info.as_dict())
    experiment = EXPERIMENT.model_copy(update={"detector_pixel_mrad": 1.897512071906628})
    ds = load_dataset(
        shared_mixture_path, DataConfig(positions_path="positions_nominal"), experiment
    )
    with h5py.File(shared_mixture_path, "r") as f:
        cube = f["datacube"][()]
        nominal = f["positions_nominal"][()]
        true = f["positions_true"][()]
    assert ds.patterns.shape == (1024, 64, 64)
    np.testing.assert_array_equal(detector_layout(ds), cube.reshape(1024, 64, 64))
    np.testing.assert_array_equal(ds.positions_nominal_A, nominal)
    np.testing.assert_array_equal(ds.positions_true_A, true)
    assert ds.pixel_size_A == pytest.approx(0.343848, abs=1e-6)  # the README's value
    # from the raster: the same grid, centred on the origin; true positions follow the frame
    raster = load_dataset(shared_mixture_path, DataConfig(), experiment)
    shift = nominal.mean(axis=0)
    np.testing.assert_allclose(raster.positions_nominal_A, nominal - shift, atol=1e-9)
    np.testing.assert_allclose(raster.positions_true_A, true - shift, atol=1e-9)


def test_simulated_file_roundtrip_through_simulate_cli_layout(tmp_path):
    # The same seed gives the same file content through write_simulation_h5.
    params = SimulationParams(scan_shape=(4, 4), detector_px=48)
    a = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(9))
    path = write_simulation_h5(a, tmp_path / "a.h5")
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["datacube"][()], a.patterns)
        np.testing.assert_array_equal(f["errors/line_A"][()], a.errors.line_A)
        assert f.attrs["rms_nominal_error_A"] > 0
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())


# ---- the loader's memory and its progress -----------------------------------------------------
def test_load_bytes_counts_the_patterns_and_one_blocks_buffers(counts, tmp_path):
    frames = frame_stack(counts).astype(np.uint16)
    rows = frames.reshape(16, 16, K, K)
    flyback = np.concatenate([rows, rows[:, :2]], axis=1).reshape(-1, K, K)
    path = tmp_path / "stack.npy"
    np.save(path, np.concatenate([np.full((3, K, K), 7, np.uint16), flyback]))
    data = DataConfig(
        scan_shape=(16, 18), frame_offset=3, flyback_columns=2, detector_crop_px=32, detector_bin=2
    )
    info = probe_file(path, data)
    kept = 256 * 16 * 16 * 4  # float32 patterns after fly-back, crop and bin
    raw = 16 * 18 * K * K * 2  # one block (all 16 rows fit 64 MiB) of stored uint16 frames
    copy = 256 * 32 * 32 * 4  # its float32 copy, cropped
    assert info.load_bytes == kept + raw + copy + 3 * kept
    assert info.as_dict()["load_bytes"] == info.load_bytes
    # without a scan shape every frame after the offset counts
    stack = probe_file(path, DataConfig(frame_offset=3))
    assert stack.load_bytes >= 288 * K * K * 4
    # the estimate bounds what loading really allocates
    tracemalloc.start()
    try:
        load_dataset(path, data, EXPERIMENT)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert kept <= peak <= info.load_bytes + (1 << 20)


def test_on_block_reports_progress_and_can_stop_a_load(sim, tmp_path, monkeypatch):
    path = tmp_path / "cube.npy"
    np.save(path, np.asarray(sim.patterns))
    monkeypatch.setattr(load_module, "_CHUNK_BYTES", 1)  # one scan row per block
    seen: list[float] = []
    load_dataset(path, DataConfig(), EXPERIMENT, on_block=seen.append)
    assert seen == [pytest.approx((i + 1) / 16) for i in range(16)]
    seen.clear()
    check_values(path, DataConfig(), on_block=seen.append)
    assert seen == [pytest.approx((i + 1) / 256) for i in range(256)]

    class Cancelled(Exception):
        pass

    def stop_at_half(fraction: float) -> None:
        if fraction >= 0.5:
            raise Cancelled

    with pytest.raises(Cancelled):
        load_dataset(path, DataConfig(), EXPERIMENT, on_block=stop_at_half)
    with pytest.raises(Cancelled):
        check_values(path, DataConfig(), on_block=stop_at_half)


def test_the_io_layer_never_imports_the_simulator():
    import subprocess
    import sys

    code = (
        "import sys, icgd_core.io, icgd_core.io.probe_file, icgd_core.io.metadata;"
        "print(sorted(m for m in sys.modules if m.startswith('icgd_core.simulate')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
