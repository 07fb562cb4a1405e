"""The job memory estimate (:mod:`icgd_core.memory`) bounds what a single-use run allocates.

A dense scan of small patterns is the case where the engine's per-position arrays (the sub-pixel
Fourier ramps of each pass and their views) weigh as much as the patterns: the run, from the
load to the result, is traced with ``tracemalloc`` (which sees NumPy's buffers) and its peak must
stay within the estimate less the process's own base.
"""

import tracemalloc

import numpy as np

from icgd_core.config import DataFormat, ReconstructionConfig
from icgd_core.io._source import FrameSource
from icgd_core.io.load import load_source
from icgd_core.memory import estimate_job_memory
from icgd_core.workflow import reconstruct

SCAN = (96, 96)
K = 16
EXPERIMENT = {  # the 16 px detector of the core fixtures' geometry (0.344 Å pixels)
    "energy_eV": 80e3,
    "semiangle_mrad": 30.0,
    "detector_pixel_mrad": 1.8975 * 64 / K,
    "scan_step_A": 0.3,
}


def _frames() -> np.ndarray:
    """Counted patterns (uint16) of a bright-field disc, ``(Ny, Nx, K, K)``."""
    yy, xx = np.indices((K, K)) - K // 2
    mean = np.where(np.hypot(yy, xx) <= 30.0 / EXPERIMENT["detector_pixel_mrad"], 400.0, 0.5)
    rng = np.random.default_rng(8)
    return rng.poisson(mean, size=(*SCAN, K, K)).astype(np.uint16)


def test_the_estimate_bounds_a_dense_scan_run():
    config = ReconstructionConfig.model_validate(
        {
            "experiment": EXPERIMENT,
            "calibration": {"enabled": False},
            # one ePIE iteration, one constrained GD iteration with the object deformed
            "schedule": {"A": 1, "B": 2, "C": 2, "final": 0},
            "hpf": {"enabled": False},
            "engine": {"upsample": 1, "batch_size": 1, "workers": 1},
            "seed": 0,
        }
    )
    frames = _frames()  # like a file on disk: allocated before tracing
    source = FrameSource(format=DataFormat.NPY, path="<memory>", location="frames in memory",
                         array=frames)
    est = estimate_job_memory(config, SCAN, (K, K))
    stack = frames.size * 4
    assert est.engine > stack  # the per-position part outweighs the patterns here
    tracemalloc.start()
    try:
        dataset = load_source(source, config.data, config.experiment, None, single_use=True)
        result = reconstruct(dataset, config)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(result.error) == 2
    assert dataset.patterns.shape[0] == 0  # the run took the patterns over
    assert stack < peak <= est.total - est.base
