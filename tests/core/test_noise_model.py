"""The modulus constraint's noise models: a Poisson oracle for the factor, then ground truth.

At the truth, the exit-wave correction must vanish on average over the noise, or the positions
drift. For Poisson counts the ``poisson`` factor's mean is exactly zero; the ``amplitude``
factor's is not where counts are sparse (``E[√n] ≈ λ`` for ``λ ≪ 1``), and on a dose-limited
simulation that bias expands the scan by percents.
"""

import json

import numpy as np
import pytest

from icgd_core.config import EngineConfig, NoiseModel, ReconstructionConfig
from icgd_core.engine import EpiePlan
from icgd_core.engine.noise import modulus_factor
from icgd_core.simulate import ErrorCase
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct

DRAWS = 200_000


def factor(model: NoiseModel, counts: np.ndarray, model_intensity: float, floor: float):
    amplitude = np.sqrt(counts)
    modulus = np.full(counts.shape, np.sqrt(model_intensity))
    residual = amplitude - modulus
    modulus_factor(amplitude, modulus, residual, model=model, modulus_floor=1e-12,
                   intensity_floor=floor)
    return residual


@pytest.mark.parametrize("mean_counts", [0.01, 0.1, 1.0, 10.0, 1000.0])
def test_poisson_factor_has_zero_mean_at_the_truth(mean_counts):
    counts = np.random.default_rng(1).poisson(mean_counts, DRAWS).astype(np.float64)
    f = factor(NoiseModel.POISSON, counts, mean_counts, floor=1.0)
    # the sample mean of DRAWS draws: zero within five standard errors
    assert abs(f.mean()) <= 5 * f.std() / np.sqrt(DRAWS)


@pytest.mark.parametrize("mean_counts", [0.01, 0.1, 1.0])
def test_amplitude_factor_is_biased_where_counts_are_sparse(mean_counts):
    counts = np.random.default_rng(1).poisson(mean_counts, DRAWS).astype(np.float64)
    f = factor(NoiseModel.AMPLITUDE, counts, mean_counts, floor=1.0)
    assert f.mean() < -10 * f.std() / np.sqrt(DRAWS)


def test_factors_agree_at_high_counts():
    # I = |Ψ|²(1 + δ): amplitude gives √(1+δ) − 1 = δ/2 − δ²/8 + …, poisson δ / (2 + ε/|Ψ|²)
    # = δ/2 − δ ε / (4|Ψ|²) + …: they differ by δ²/8 + |δ| ε / (4|Ψ|²) at most
    model_intensity, delta = 1e6, np.array([-0.01, -1e-3, 1e-3, 0.01])
    counts = model_intensity * (1 + delta)
    a = factor(NoiseModel.AMPLITUDE, counts, model_intensity, floor=1.0)
    p = factor(NoiseModel.POISSON, counts, model_intensity, floor=1.0)
    assert np.all(np.abs(p - a) <= delta**2 / 4 + 1e-6 * np.abs(delta)), (p, a)
    assert np.all(np.abs(p - a) < 0.01 * np.abs(a))


def test_dark_model_pixels_stay_finite_and_inputs_are_kept():
    amplitude = np.array([0.0, 1.0, 3.0])
    kept = amplitude.copy()
    for model in (NoiseModel.AMPLITUDE, NoiseModel.POISSON):
        modulus = np.zeros(3)
        residual = amplitude - modulus
        modulus_factor(amplitude, modulus, residual, model=model, modulus_floor=1e-6,
                       intensity_floor=0.5)
        assert np.all(np.isfinite(residual)), model
        np.testing.assert_array_equal(amplitude, kept)


def test_unknown_model_is_refused():
    a = np.ones(2)
    with pytest.raises(ValueError, match="NoiseModel"):
        modulus_factor(a, a.copy(), a.copy(), model="gaussian", modulus_floor=1e-6,
                       intensity_floor=1.0)


def _scale_and_rms(positions_A, truth_A):
    error = positions_A - truth_A
    error -= error.mean(axis=0)
    centred = truth_A - truth_A.mean(axis=0)
    matrix, *_ = np.linalg.lstsq(centred, error, rcond=None)
    return float(np.trace(matrix) / 2), float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


def test_poisson_model_keeps_dose_limited_positions_unexpanded(make_simulation):
    """No position error, 9·10⁴ electrons per position, conventional GD.

    Per-position noise of a few 0.01 Å averages over 400 positions to a global-scale standard
    error below 0.1 %; 0.5 % leaves room for the noise-free drift (about 0.2 %). ``amplitude``
    expands the scan by about 3 % on the same data.
    """
    sim = make_simulation(ErrorCase.NONE, scan_shape=(20, 20), dose=1e6, seed=7)
    dataset = dataset_from_simulation(sim)
    base = json.loads(sim.to_config().model_dump_json())
    base.update(mode="gd", schedule={"A": 20, "B": 100, "C": 130, "final": 0},
                calibration={"enabled": False})
    results = {}
    for model in (NoiseModel.AMPLITUDE, NoiseModel.POISSON):
        base["engine"]["noise_model"] = model.value
        result = reconstruct(dataset, ReconstructionConfig.model_validate(base))
        results[model] = _scale_and_rms(result.positions_final_A, dataset.positions_true_A)
    scale, rms = results[NoiseModel.POISSON]
    assert abs(scale) <= 0.005, results
    assert rms <= 0.05, results
    assert results[NoiseModel.AMPLITUDE][0] > 0.01, f"the data no longer show the bias: {results}"


@pytest.mark.parametrize(
    ("scale", "expected"),
    [(1.0, NoiseModel.AMPLITUDE), (None, NoiseModel.POISSON)],
    ids=["fractions", "counts"],
)
def test_auto_picks_poisson_for_counted_data(sim_none_16, scale, expected):
    patterns = dataset_from_simulation(sim_none_16).patterns
    if scale is None:
        patterns = np.random.default_rng(2).poisson(patterns * 1e4).astype(np.float32)
    assert EpiePlan(patterns, EngineConfig()).noise_model is expected
    for model in (NoiseModel.AMPLITUDE, NoiseModel.POISSON):
        assert EpiePlan(patterns, EngineConfig(noise_model=model)).noise_model is model
