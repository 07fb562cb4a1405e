"""A reconstruction holds the patterns once, and the loader keeps no mapping of its source.

A single-use dataset (``load_dataset(..., single_use=True)``) hands its patterns to
:func:`reconstruct`, which turns them into the engine's amplitudes in place; a shared dataset is
copied and left alone. Both paths give the same bits; the single-use one allocates one
pattern-sized array less (measured with ``tracemalloc``, which sees NumPy's allocations).
"""

import dataclasses
import json
import tracemalloc
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_io_formats_merlin import write_mib

from icgd_core.config import (
    DataConfig,
    EngineConfig,
    ReconstructionConfig,
    check_geometry,
)
from icgd_core.engine import EpiePlan, initial_state
from icgd_core.io import Dataset, load_dataset
from icgd_core.physics import make_probe
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct
from icgd_core.workflow_start import transpose_patterns

SCHEDULE = {"A": 2, "B": 5, "C": 7, "final": 2}


def _config(sim, **sections) -> ReconstructionConfig:
    data = json.loads(sim.to_config().model_dump_json())
    data["schedule"] = SCHEDULE
    data["engine"]["workers"] = 1
    data["line"]["pieces_every"] = 2
    for key, value in sections.items():
        data[key] = {**data[key], **value}
    return ReconstructionConfig.model_validate(data)


def _single_use(dataset: Dataset) -> Dataset:
    """A copy of ``dataset`` whose patterns are a fresh array it alone holds."""
    patterns = np.array(dataset.patterns)
    patterns.flags.writeable = False
    return dataclasses.replace(dataset, patterns=patterns, single_use=True)


def _assert_same(a, b) -> None:
    for name in ("object", "probe", "positions_final_A", "positions_calibrated_A"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.error == b.error
    assert a.position_update_rms_A == b.position_update_rms_A
    assert a.shifts.keys() == b.shifts.keys()
    for key in a.shifts:
        np.testing.assert_array_equal(a.shifts[key], b.shifts[key], err_msg=key)


@pytest.fixture(scope="module")
def small(sim_compress_16):
    return sim_compress_16, dataset_from_simulation(sim_compress_16)


@pytest.mark.parametrize("calibration", [True, False])
def test_single_use_run_is_bit_identical_to_the_copying_run(small, calibration):
    sim, shared = small
    config = _config(sim, calibration={"enabled": calibration})
    before = np.array(shared.patterns)
    reference = reconstruct(shared, config)  # the copying path, as before single_use
    np.testing.assert_array_equal(shared.patterns, before)  # a shared dataset is left alone
    owned = _single_use(shared)
    result = reconstruct(owned, config)
    _assert_same(reference, result)
    assert owned.patterns.shape == (0, *before.shape[1:])  # handed over: the dataset is spent
    with pytest.raises(ValueError, match="taken by an earlier reconstruction"):
        reconstruct(owned, config)


def test_single_use_resume_is_bit_identical_to_the_uninterrupted_run(small):
    sim, shared = small
    config = _config(sim)
    captured = []
    reference = reconstruct(shared, config, checkpoint_every=4, on_checkpoint=captured.append)
    resumed = reconstruct(_single_use(shared), config, resume_from=captured[0])
    _assert_same(reference, resumed)


def test_counted_data_single_use_matches_and_keeps_the_dose_check(counts):
    config = _config(counts)
    shared = dataset_from_simulation(counts)
    assert np.all(np.mod(shared.patterns, 1) == 0)  # counted: Poisson model, dose premise
    _assert_same(reconstruct(shared, config), reconstruct(_single_use(shared), config))


def test_shared_dataset_cannot_be_taken(small):
    _, shared = small
    with pytest.raises(ValueError, match="single_use=True"):
        shared.take_patterns()


def test_in_place_transposition_equals_the_copy():
    rng = np.random.default_rng(3)
    patterns = rng.poisson(5.0, size=(150, 16, 16)).astype(np.float32)
    expected = np.ascontiguousarray(np.swapaxes(patterns, -1, -2))
    view = transpose_patterns(patterns, owned=False)
    np.testing.assert_array_equal(view, expected)
    assert np.shares_memory(view, patterns)
    mine = patterns.copy()
    out = transpose_patterns(mine, owned=True)
    assert out is mine
    assert out.flags.c_contiguous
    np.testing.assert_array_equal(out, expected)


def test_plan_overwrites_only_what_it_is_handed():
    rng = np.random.default_rng(4)
    intensities = rng.poisson(9.0, size=(40, 16, 16)).astype(np.float32)
    copy_plan = EpiePlan(intensities, EngineConfig())
    mine = intensities.copy()
    plan = EpiePlan(mine, EngineConfig(), overwrite=True)
    assert np.shares_memory(plan.amplitudes, mine)  # no second stack
    assert not np.shares_memory(copy_plan.amplitudes, intensities)
    np.testing.assert_array_equal(plan.amplitudes, copy_plan.amplitudes)
    np.testing.assert_array_equal(plan.amplitudes, np.sqrt(intensities))
    assert plan.total_intensity == copy_plan.total_intensity
    assert plan.noise_model is copy_plan.noise_model
    read_only = intensities.copy()
    read_only.flags.writeable = False
    kept = EpiePlan(read_only, EngineConfig(), overwrite=True)  # not writeable: copied
    assert not np.shares_memory(kept.amplitudes, read_only)


def _peak_bytes(dataset: Dataset, config: ReconstructionConfig) -> int:
    """Peak of the memory ``reconstruct`` allocates (tracemalloc, NumPy's data included)."""
    tracemalloc.start()
    try:
        reconstruct(dataset, config)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_single_use_run_allocates_one_pattern_stack_less(make_simulation):
    sim = make_simulation(scan_shape=(16, 16), detector_px=96)
    config = _config(sim, calibration={"enabled": False},
                     schedule={"A": 1, "B": 1, "C": 1, "final": 1})
    shared = dataset_from_simulation(sim)
    stack = shared.patterns.nbytes  # 9 MiB: more than the object and the work buffers
    copying = _peak_bytes(shared, config)
    owned = _single_use(shared)  # allocated before tracing, like the loaded patterns
    single = _peak_bytes(owned, config)
    assert copying - single > 0.9 * stack
    assert single < copying - stack + 0.1 * stack


# -- the loader ------------------------------------------------------------------------------


def _mapped(path: Path) -> bool:
    """Whether this process maps ``path`` (Linux ``/proc/self/maps``)."""
    target = str(path.resolve())
    maps = Path("/proc/self/maps").read_text()
    return any(line.rstrip().endswith(target) for line in maps.splitlines())


def _write(fmt: str, folder: Path, frames: np.ndarray) -> tuple[Path, DataConfig]:
    n = frames.shape[0]
    if fmt == "npy":
        path = folder / "d.npy"
        np.save(path, frames.reshape(8, n // 8, *frames.shape[1:]))
        return path, DataConfig()
    if fmt == "mib":
        return write_mib(folder / "d.mib", frames), DataConfig(scan_shape=(8, n // 8))
    path = folder / "d.h5"
    with h5py.File(path, "w") as f:
        f["datacube"] = frames.reshape(8, n // 8, *frames.shape[1:])
    return path, DataConfig(dataset_path="/datacube")


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc/self/maps")
@pytest.mark.parametrize("fmt", ["npy", "mib", "hdf5"])
def test_loader_keeps_no_mapping_of_the_source(fmt, tmp_path, sim_compress_16):
    rng = np.random.default_rng(5)
    frames = rng.poisson(30.0, size=(64, 32, 32)).astype(np.uint16)
    path, data = _write(fmt, tmp_path, frames)
    mapped_during: list[bool] = []
    dataset = load_dataset(path, data, sim_compress_16.params.experiment(),
                           on_block=lambda _: mapped_during.append(_mapped(path)))
    assert mapped_during
    assert not any(mapped_during)
    assert not _mapped(path)
    expected = np.fft.ifftshift(frames.astype(np.float32), axes=(-2, -1))
    np.testing.assert_array_equal(dataset.patterns, expected)
    assert not dataset.single_use
    spent = load_dataset(path, data, sim_compress_16.params.experiment(), single_use=True)
    taken = spent.take_patterns()
    assert taken.flags.writeable
    np.testing.assert_array_equal(taken, expected)


def test_initial_probe_intensity_is_the_whole_stack_mean(small):
    sim, shared = small
    config = _config(sim)
    patterns = np.array(shared.patterns)
    patterns[:7] -= 0.01  # some negative values, counted as zero
    geometry = check_geometry(config, patterns.shape[-2:])
    assert geometry.pixel_size_A == pytest.approx(shared.pixel_size_A)
    state = initial_state(patterns, shared.positions_nominal_A, geometry, config.experiment,
                          config.data)
    whole = float(np.mean(np.sum(np.maximum(patterns, 0), axis=(1, 2), dtype=np.float64)))
    probe = make_probe(state.window_px, config.experiment.energy_eV,
                       config.experiment.semiangle_mrad, config.experiment.pixel_invA,
                       config.experiment.aberrations_full(), total_intensity=whole)
    np.testing.assert_array_equal(state.probe, probe)
