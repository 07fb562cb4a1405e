"""iCGD recovers every class of scan-position error on simulated ground truth.

Noise-free simulations (20×20 raster at 0.3 Å, 32×32 for the broad Gaussian displacement;
48-px detector, 0.344 Å pixel) of each error class of ``icgd_core.simulate``; ``icgd`` and
conventional ``gd`` run the same short schedule from the nominal raster without calibration
(stage 0 is tested on its own), and residuals are RMS distances to the true positions after
removing the mean translation. Two specimens:

- **smooth** columns (σ 0.4 Å, the simulator's default): their scattering ends inside the
  detector, the default single grid holds the object, and plain GD is already good;
- **sharp** columns (σ 0.15 Å, like a real projected potential): they scatter beyond the
  detector edge, which the simulation loses as a real detector does (``oversample`` 2), and the
  reconstruction runs on a twice finer grid (``engine.upsample`` 2) that leaves the unmeasured
  frequencies free. This is the regime of the paper: conventional GD copies the lattice into
  its shift vectors and misreads the affine classes, which iCGD's constraints isolate.

The floor of 0.01 Å is the drift allowed with no error at all (issue #3); below it the
positions are as good as the data define them, so each class is held to
``max(0.2 × nominal, floor)``.
"""

import json
from dataclasses import dataclass

import numpy as np
import pytest

from icgd_core.config import ReconstructionConfig
from icgd_core.simulate import ErrorCase
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct

pytestmark = pytest.mark.slow

SCHEDULE = {"A": 20, "B": 100, "C": 130, "final": 10}
FLOOR_A = 0.01
CASES = list(ErrorCase)
# The Gaussian displacement (σ 7 Å) is nearly a translation over a 6 Å scan: give it room.
SCAN_SHAPES = {ErrorCase.GAUSSIAN: (32, 32)}


@dataclass(frozen=True)
class Specimen:
    column_sigma_A: float | None  # none: the simulator's default
    oversample: int
    upsample: int


SMOOTH = Specimen(column_sigma_A=None, oversample=1, upsample=1)
SHARP = Specimen(column_sigma_A=0.15, oversample=2, upsample=2)


def rms_error_A(positions_A, truth_A) -> float:
    error = positions_A - truth_A
    error = error - error.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


@pytest.fixture(scope="module")
def runs(make_simulation):
    """Residuals per mode for (specimen, case), computed once on first use."""
    cache: dict[tuple[Specimen, ErrorCase, tuple[str, ...], int], dict[str, float]] = {}

    def get(specimen: Specimen, case: ErrorCase, modes=("gd", "icgd"), upsample=None):
        upsample = specimen.upsample if upsample is None else upsample
        key = (specimen, case, modes, upsample)
        if key not in cache:
            scan = SCAN_SHAPES.get(case, (20, 20))
            sim = make_simulation(case, scan_shape=scan, detector_px=48, seed=7,
                                  oversample=specimen.oversample,
                                  column_sigma_A=specimen.column_sigma_A)
            dataset = dataset_from_simulation(sim)
            base = json.loads(sim.to_config().model_dump_json())
            base.update(schedule=SCHEDULE, calibration={"enabled": False})
            base["line"]["pieces_every"] = 20
            base["engine"]["upsample"] = upsample
            truth = dataset.positions_true_A
            residual = {"nominal": rms_error_A(dataset.positions_nominal_A, truth)}
            for mode in modes:
                config = ReconstructionConfig.model_validate({**base, "mode": mode})
                result = reconstruct(dataset, config)
                residual[mode] = rms_error_A(result.positions_final_A, truth)
            cache[key] = residual
        return cache[key]

    return get


SPECIMENS = {"smooth": SMOOTH, "sharp": SHARP}


def _group(specimen: Specimen, case: ErrorCase) -> pytest.MarkDecorator:
    """The tests that read one (specimen, case) run share a worker, so it is computed once."""
    return pytest.mark.xdist_group(f"accuracy-{specimen.upsample}-{case.value}")


@pytest.mark.parametrize(
    ("specimen", "case"),
    [
        pytest.param(specimen, case, marks=_group(specimen, case), id=f"{case.value}-{name}")
        for name, specimen in SPECIMENS.items()
        for case in CASES
    ],
)
def test_icgd_recovers_each_error_class(runs, specimen, case):
    r = runs(specimen, case)
    assert r["icgd"] <= max(0.2 * r["nominal"], FLOOR_A), r
    if case is not ErrorCase.NONE:
        assert r["nominal"] > 2 * FLOOR_A, f"the {case.value} case has too little error: {r}"


@pytest.mark.parametrize(
    "specimen",
    [
        pytest.param(specimen, marks=_group(specimen, ErrorCase.NONE), id=name)
        for name, specimen in SPECIMENS.items()
    ],
)
def test_icgd_keeps_error_free_positions(runs, specimen):
    assert runs(specimen, ErrorCase.NONE)["icgd"] <= FLOOR_A


# On smooth columns plain GD reaches the same floor as iCGD (about 0.005 Å here); where it
# converges on the affine cases first (compression, the Gaussian), the two differ below it.
NO_WORSE_THAN_GD = {
    "smooth": [ErrorCase.SHEAR, ErrorCase.ROTATION, ErrorCase.FLAGS_SKIPS, ErrorCase.NOISE,
               ErrorCase.MIXTURE],
    "sharp": [c for c in CASES if c is not ErrorCase.NONE],
}


@pytest.mark.parametrize(
    ("specimen", "case"),
    [
        pytest.param(
            SPECIMENS[name], case, marks=_group(SPECIMENS[name], case), id=f"{name}-{case.value}"
        )
        for name, cases in NO_WORSE_THAN_GD.items()
        for case in cases
    ],
)
def test_icgd_no_worse_than_conventional_gd(runs, specimen, case):
    r = runs(specimen, case)
    assert r["icgd"] <= r["gd"], r


# The affine classes (and the mixture that holds them) are where the correlation effect hurts
# conventional GD most: its shift vectors follow the lattice instead of the distortion.
AFFINE_CASES = [ErrorCase.COMPRESS, ErrorCase.SHEAR, ErrorCase.ROTATION, ErrorCase.MIXTURE]


@pytest.mark.parametrize(
    "case",
    [pytest.param(case, marks=_group(SHARP, case), id=case.value) for case in AFFINE_CASES],
)
def test_icgd_beats_conventional_gd_threefold_on_affine_errors(runs, case):
    r = runs(SHARP, case)
    assert r["icgd"] <= r["gd"] / 3, r


@_group(SHARP, ErrorCase.NONE)  # shares the upsampled run of that group
def test_a_coarse_grid_drifts_on_sharp_columns(runs):
    """Why the sharp specimen is reconstructed upsampled: the measured intensities depend on
    object frequencies up to the detector edge plus the aperture (2.2 1/Å), beyond what a grid
    of the detector's own pixel holds (1.45 1/Å), so even with exact positions plain GD wanders
    off by far more than the floor; the finer grid keeps it there."""
    coarse = runs(SHARP, ErrorCase.NONE, modes=("gd",), upsample=1)
    assert coarse["gd"] > 3 * FLOOR_A, coarse
    assert runs(SHARP, ErrorCase.NONE)["gd"] <= FLOOR_A
