"""iCGD recovers every class of scan-position error on simulated ground truth.

Noise-free simulations (20×20 raster at 0.3 Å, 32×32 for the broad Gaussian displacement;
48-px detector, 0.344 Å pixel) of each error
class of ``icgd_core.simulate``; ``icgd`` and conventional ``gd`` run the same short schedule
from the nominal raster without calibration (stage 0 is tested on its own), and residuals are
RMS distances to the true positions after removing the mean translation.

The floor of 0.01 Å is the drift allowed with no error at all (the correlation effect of the GD
update on an atomic lattice, issue #3); below it the positions are as good as the data define
them, so each class is held to ``max(0.2 × nominal, floor)``.
"""

import json

import numpy as np
import pytest

from icgd_core.config import ReconstructionConfig
from icgd_core.io import dataset_from_simulation
from icgd_core.simulate import ErrorCase
from icgd_core.workflow import reconstruct

SCHEDULE = {"A": 20, "B": 100, "C": 130, "final": 10}
FLOOR_A = 0.01
CASES = list(ErrorCase)
# The Gaussian displacement (σ 7 Å) is nearly a translation over a 6 Å scan: give it room.
SCAN_SHAPES = {ErrorCase.GAUSSIAN: (32, 32)}


def rms_error_A(positions_A, truth_A) -> float:
    error = positions_A - truth_A
    error = error - error.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


@pytest.fixture(scope="module")
def runs(make_simulation):
    """Residuals of both modes per case, computed once per case on first use."""
    cache: dict[ErrorCase, dict[str, float]] = {}

    def get(case: ErrorCase) -> dict[str, float]:
        if case not in cache:
            scan = SCAN_SHAPES.get(case, (20, 20))
            sim = make_simulation(case, scan_shape=scan, detector_px=48, seed=7)
            dataset = dataset_from_simulation(sim)
            base = json.loads(sim.to_config().model_dump_json())
            base.update(schedule=SCHEDULE, calibration={"enabled": False})
            base["line"]["pieces_every"] = 20
            truth = dataset.positions_true_A
            residual = {"nominal": rms_error_A(dataset.positions_nominal_A, truth)}
            for mode in ("gd", "icgd"):
                config = ReconstructionConfig.model_validate({**base, "mode": mode})
                result = reconstruct(dataset, config)
                residual[mode] = rms_error_A(result.positions_final_A, truth)
            cache[case] = residual
        return cache[case]

    return get


@pytest.mark.parametrize("case", CASES, ids=[c.value for c in CASES])
def test_icgd_recovers_each_error_class(runs, case):
    r = runs(case)
    assert r["icgd"] <= max(0.2 * r["nominal"], FLOOR_A), r
    if case is not ErrorCase.NONE:
        assert r["nominal"] > 2 * FLOOR_A, f"the {case.value} case has too little error: {r}"


def test_icgd_keeps_error_free_positions(runs):
    assert runs(ErrorCase.NONE)["icgd"] <= FLOOR_A


NO_WORSE_THAN_GD = [
    ErrorCase.SHEAR, ErrorCase.ROTATION, ErrorCase.FLAGS_SKIPS, ErrorCase.NOISE, ErrorCase.MIXTURE
]


@pytest.mark.parametrize("case", NO_WORSE_THAN_GD, ids=[c.value for c in NO_WORSE_THAN_GD])
def test_icgd_no_worse_than_conventional_gd(runs, case):
    r = runs(case)
    assert r["icgd"] <= r["gd"], r
