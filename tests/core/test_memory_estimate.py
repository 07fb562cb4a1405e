"""The job memory estimate (:mod:`icgd_core.memory`) bounds what a single-use run allocates.

A dense scan of small patterns is the case where the engine's per-position arrays (the sub-pixel
Fourier ramps of each pass and their views) weigh as much as the patterns; a sparse scan with
``engine.update = simultaneous`` the case where the object update's float64 sums over the object
grid do. The run, from the load to the result, is traced with ``tracemalloc`` (which sees
NumPy's buffers) and its peak must stay within the estimate less the process's own base.
"""

import tracemalloc

import numpy as np

from icgd_core.config import DataFormat, ReconstructionConfig
from icgd_core.io._source import FrameSource
from icgd_core.io.load import load_source
from icgd_core.memory import (
    SIMULTANEOUS_OBJECT_BYTES,
    estimate_job_memory,
    ramp_bytes_per_pixel,
)
from icgd_core.workflow import reconstruct

SCAN = (96, 96)
K = 16
EXPERIMENT = {  # the 16 px detector of the core fixtures' geometry (0.344 Å pixels)
    "energy_eV": 80e3,
    "semiangle_mrad": 30.0,
    "detector_pixel_mrad": 1.8975 * 64 / K,
    "scan_step_A": 0.3,
}


def _frames(scan: tuple[int, int] = SCAN) -> np.ndarray:
    """Counted patterns (uint16) of a bright-field disc, ``(Ny, Nx, K, K)``."""
    yy, xx = np.indices((K, K)) - K // 2
    mean = np.where(np.hypot(yy, xx) <= 30.0 / EXPERIMENT["detector_pixel_mrad"], 400.0, 0.5)
    rng = np.random.default_rng(8)
    return rng.poisson(mean, size=(*scan, K, K)).astype(np.uint16)


def _config(engine: dict, step_A: float = EXPERIMENT["scan_step_A"]) -> ReconstructionConfig:
    """One ePIE iteration, one constrained GD iteration with the object deformed."""
    return ReconstructionConfig.model_validate(
        {
            "experiment": {**EXPERIMENT, "scan_step_A": step_A},
            "calibration": {"enabled": False},
            "schedule": {"A": 1, "B": 2, "C": 2, "final": 0},
            "hpf": {"enabled": False},
            "engine": {"upsample": 1, "workers": 1, **engine},
            "seed": 0,
        }
    )


def _traced_peak(frames: np.ndarray, config: ReconstructionConfig) -> int:
    """Peak bytes allocated from loading ``frames`` (single use) to the reconstruction."""
    source = FrameSource(format=DataFormat.NPY, path="<memory>", location="frames in memory",
                         array=frames)
    tracemalloc.start()
    try:
        dataset = load_source(source, config.data, config.experiment, None, single_use=True)
        result = reconstruct(dataset, config)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(result.error) == 2
    assert dataset.patterns.shape[0] == 0  # the run took the patterns over
    return peak


def test_the_estimate_bounds_a_dense_scan_run():
    config = _config({"batch_size": 1})
    frames = _frames()  # like a file on disk: allocated before tracing
    est = estimate_job_memory(config, SCAN, (K, K))
    stack = frames.size * 4
    assert est.engine > stack  # the per-position part outweighs the patterns here
    peak = _traced_peak(frames, config)
    assert stack < peak <= est.total - est.base


def test_the_estimate_bounds_a_simultaneous_run_over_a_large_object():
    # 24 x 24 positions 4 Å apart (about 12 px; windows of 16 px): a 358-pixel-square object
    # against 0.6 MB of patterns, one position per mini-batch
    scan = (24, 24)
    config = _config({"update": "simultaneous", "batch_size": 1}, step_A=4.0)
    frames = _frames(scan)
    est = estimate_job_memory(config, scan, (K, K))
    sums = SIMULTANEOUS_OBJECT_BYTES * est.object_shape[0] * est.object_shape[1]
    assert est.object > est.engine + est.patterns  # the object's arrays dominate here
    peak = _traced_peak(frames, config)
    # The object update's float64 sums are what the run needs beyond the sequential figure.
    assert est.total - est.base - sums < peak <= est.total - est.base


def test_a_gpu_run_is_estimated_by_its_host_memory():
    scan = (64, 64)
    n = scan[0] * scan[1]
    gpu = [_config({"update": "simultaneous", "device": "gpu", "batch_size": b})
           for b in (1, 4096)]
    cpu = [_config({"update": "simultaneous", "batch_size": b}) for b in (1, 4096)]
    sequential = estimate_job_memory(_config({}), scan, (K, K))
    small, large = (estimate_job_memory(c, scan, (K, K)) for c in gpu)
    cpu_small, cpu_large = (estimate_job_memory(c, scan, (K, K)) for c in cpu)
    # The mini-batch arrays live on the device: the batch size does not change the host's need,
    # as it does on the CPU; nor do the object update's sums.
    assert small == large
    assert cpu_large.engine > cpu_small.engine > small.engine
    assert small.object == sequential.object < cpu_small.object
    # The ramps are made on the host before they are copied to the device.
    assert small.engine > n * K * ramp_bytes_per_pixel(8)
    assert small.patterns == sequential.patterns


def test_the_hpf_fit_stays_within_its_share_of_the_estimate():
    """The HPF fit at C holds a basis per fitted peak: on shift maps with more lattice peaks
    than :data:`~icgd_core.memory.HPF_MAX_FIT_PEAKS`, it fits that many and its traced peak
    stays within ``N × peaks × HPF_FIT_BYTES``, the share the estimate counts."""
    from icgd_core.constraints.hpf import MAX_FIT_PEAKS, hpf_maps
    from icgd_core.memory import HPF_FIT_BYTES

    ny = nx = 72
    step = 0.3
    rng = np.random.default_rng(4)
    iy, ix = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    maps = 1e-3 * rng.normal(size=(2, ny, nx))
    frequencies = set()
    while len(frequencies) < 2 * MAX_FIT_PEAKS:  # distinct grid frequencies, above the cut
        fy, fx = int(rng.integers(8, ny // 2 - 2)), int(rng.integers(-nx // 2 + 2, nx // 2 - 2))
        frequencies.add((fy, fx))
    for fy, fx in frequencies:
        phase = 2 * np.pi * (fy * iy / ny + fx * ix / nx)
        maps += 0.05 * np.stack([np.cos(phase), np.sin(phase)])
    k_cut = 4.0 / (ny * step)
    tracemalloc.start()
    try:
        result = hpf_maps(maps, step, k_cut, 5.0)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    n = ny * nx
    assert len(result.peaks_invA) == MAX_FIT_PEAKS  # the cap holds, and the test is at it
    assert peak <= n * MAX_FIT_PEAKS * HPF_FIT_BYTES
