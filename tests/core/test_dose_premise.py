"""Position refinement checks its premise on counted data: enough electrons per pattern.

Below ``positions.min_counts_per_position`` (3000 by default) the refined positions end
farther from the truth than the nominal raster (measured numbers in the field's docstring),
so the run is refused with the reason and the fix instead of returning a confident wrong
answer. Uncounted (fractional) intensities have no absolute scale and are not judged.
"""

import numpy as np
import pytest

from icgd_core.config import ConfigError, ReconstructionConfig
from icgd_core.simulate import ErrorCase, SimulationParams, simulate
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct

SCHEDULE = {"A": 1, "B": 2, "C": 3, "final": 1}


def _run(dose: float | None, **changes):
    params = SimulationParams(
        scan_shape=(6, 6), detector_px=32, detector_pixel_mrad=3.795, dose_e_per_A2=dose
    )
    sim = simulate(ErrorCase.NOISE, params, np.random.default_rng(1))
    data = sim.to_config().model_dump(mode="json")
    data["schedule"] = SCHEDULE
    data["calibration"]["enabled"] = False
    for section, values in changes.items():
        if isinstance(values, dict):
            data[section] = {**data[section], **values}
        else:
            data[section] = values
    return sim, reconstruct(dataset_from_simulation(sim), ReconstructionConfig.model_validate(data))


def test_dark_counted_patterns_refuse_position_refinement_with_the_fix():
    with pytest.raises(ConfigError) as refused:
        _run(1e4)  # 0.3 Å steps: about 900 electrons per pattern
    message = str(refused.value)
    assert message.startswith("mode:")
    assert "positions.min_counts_per_position" in message
    assert "mode = none" in message
    mean = float(refused.value.args[0].split("hold ")[1].split(" electrons")[0])
    assert 500 < mean < 1500


@pytest.mark.parametrize(
    "changes", [{"mode": "none"}, {"positions": {"min_counts_per_position": 0}}]
)
def test_the_refusal_says_what_works(changes):
    sim, result = _run(1e4, **changes)
    assert result.positions_final_A.shape == sim.positions_true_A.shape


def test_bright_and_uncounted_patterns_are_refined():
    for dose in (1e5, None):  # ~9000 electrons per pattern; noise-free fractions
        _, result = _run(dose)
        assert np.isfinite(result.positions_final_A).all()
