"""Shared small simulated datasets for the core tests (session-scoped, built once).

- ``make_simulation(case, *, scan_shape=(16, 16), detector_px=48, dose=None, seed=0)``: a cached
  factory of :class:`icgd_core.simulate.Simulation` (80 kV, 30 mrad, 0.3 Å step, MoS2-like). The
  detector pixel is ``1.8975 · 64 / detector_px`` mrad, so the real-space pixel stays 0.344 Å
  (that of the shared data) and the engine's gridded forward model matches the simulator's
  analytic one to ~1e-3 (L1, relative) at any window size.
- ``sim_none_16``, ``sim_compress_16``: 16×16 scan, 48-px detector, noise-free.
- ``sim_mixture_24``: 24×24 scan, 64-px detector, every error class, noise-free.
- ``sim_mixture_24_dose``: the same positions with Poisson noise at 1e5 e/Å² (9000 e/position).
- ``dataset_none_16``, ``dataset_mixture_24``: those simulations written to HDF5 and loaded with
  :func:`icgd_core.io.load_dataset` (ifftshifted patterns, raster and true positions).
- ``shared_mixture_path``: the independent multislice dataset in ../shared/data (skips when
  it is absent).
"""

import os
from pathlib import Path

import numpy as np
import pytest

from icgd_core.config import DataConfig
from icgd_core.io import load_dataset
from icgd_core.simulate import CrystalParams, ErrorCase, SimulationParams, simulate
from icgd_core.simulate.writer import write_simulation_h5

# shared/ lies beside the checkout (for developers and CI alike)
SHARED_DATA = Path(__file__).resolve().parents[3] / "shared" / "data"


@pytest.fixture(scope="session")
def make_simulation():
    cache = {}

    def make(
        case=ErrorCase.NONE,
        *,
        scan_shape=(16, 16),
        detector_px=48,
        dose=None,
        seed=0,
        oversample=1,
        column_sigma_A=None,
        defocus_A=0.0,
    ):
        key = (ErrorCase(case), tuple(scan_shape), detector_px, dose, seed, oversample,
               column_sigma_A, defocus_A)
        if key not in cache:
            crystal = CrystalParams() if column_sigma_A is None else CrystalParams(
                column_sigma_A=column_sigma_A
            )
            params = SimulationParams(
                scan_shape=tuple(scan_shape),
                detector_px=detector_px,
                detector_pixel_mrad=1.8975 * 64 / detector_px,
                dose_e_per_A2=dose,
                oversample=oversample,
                crystal=crystal,
                defocus_A=defocus_A,
            )
            cache[key] = simulate(key[0], params, np.random.default_rng(seed))
        return cache[key]

    return make


@pytest.fixture(scope="session")
def sim_none_16(make_simulation):
    return make_simulation(ErrorCase.NONE)


@pytest.fixture(scope="session")
def sim_compress_16(make_simulation):
    return make_simulation(ErrorCase.COMPRESS)


@pytest.fixture(scope="session")
def sim_mixture_24(make_simulation):
    return make_simulation(ErrorCase.MIXTURE, scan_shape=(24, 24), detector_px=64)


@pytest.fixture(scope="session")
def sim_mixture_24_dose(make_simulation):
    return make_simulation(ErrorCase.MIXTURE, scan_shape=(24, 24), detector_px=64, dose=1e5)


@pytest.fixture(scope="module")
def sim(sim_compress_16):
    """The io tests' simulation: compression errors, 16×16 scan, 48-px detector."""
    return sim_compress_16


@pytest.fixture(scope="module")
def counts(make_simulation):
    """Integer-valued patterns (Poisson at 1e5 e/Å²), 16×16 scan, 48-px detector."""
    return make_simulation(ErrorCase.NONE, dose=1e5)


def _load(sim, tmp_path_factory, name):
    path = write_simulation_h5(sim, tmp_path_factory.mktemp("sim") / f"{name}.h5")
    return load_dataset(path, DataConfig(), sim.params.experiment())


@pytest.fixture(scope="session")
def dataset_none_16(sim_none_16, tmp_path_factory):
    return _load(sim_none_16, tmp_path_factory, "none_16")


@pytest.fixture(scope="session")
def dataset_mixture_24(sim_mixture_24, tmp_path_factory):
    return _load(sim_mixture_24, tmp_path_factory, "mixture_24")


@pytest.fixture(scope="session")
def shared_mixture_path():
    path = SHARED_DATA / "mos2_df0A_32x32_h_mixture.h5"
    if not path.exists():
        if os.environ.get("CI") == "true":
            pytest.fail(f"{path} is missing: CI lays shared/ beside the checkout")
        pytest.skip(f"{path} is not available")
    return path
