"""Noise-aware position estimation (issue #11 item 2): the jitter's empirical-Bayes shrinkage.

At finite dose plain GD fits the noise in the part of the shifts no constraint claims (the scan
jitter). Measured on the simulation below (20×20 raster at 0.3 Å, 48-px detector, the
simulator's smooth columns, 0.1 Å jitter per axis = 0.137 Å RMS, 1e5 e/Å² = 9000 electrons
per position, schedule A 20 / B 100 / C 130 / final 10, seed 7): conventional GD ends at
0.103 Å, iCGD without the prior at 0.105 Å, iCGD with ``positions.noise_prior`` (the default)
at 0.083 Å; the Cramér–Rao bound of one position with the true object and probe is 0.066 Å.
The bound 0.095 Å sits between the two with ≥ 0.01 Å margin each side.
"""

import json

import numpy as np
import pytest

from icgd_core.config import ReconstructionConfig
from icgd_core.constraints import cramer_rao_A2, jitter_map_step, jitter_prior, jitter_weights
from icgd_core.simulate import ErrorCase
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct

SCHEDULE = {"A": 20, "B": 100, "C": 130, "final": 10}
BOUND_A = 0.095


def rms_error_A(positions_A, truth_A) -> float:
    error = positions_A - truth_A
    error = error - error.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


def _config(sim, **positions) -> ReconstructionConfig:
    base = json.loads(sim.to_config().model_dump_json())
    base.update(schedule=SCHEDULE, calibration={"enabled": False}, mode="icgd")
    base["line"]["pieces_every"] = 20
    base["positions"].update(positions)
    return ReconstructionConfig.model_validate(base)


def test_jitter_prior_recovers_spread_and_noise_factor():
    rng = np.random.default_rng(3)
    n = 4000
    bound = rng.uniform(0.2, 3.0, (n, 2)) * 0.03**2  # Å², ~10× spread like Σ|g|²'s
    s = np.array([0.1, 0.07])
    estimate = rng.normal(0, s, (n, 2)) + rng.normal(0, np.sqrt(2.5 * bound))
    prior = jitter_prior(estimate, bound)
    assert prior.information_factor == pytest.approx(2.5, rel=0.25)
    np.testing.assert_allclose(np.sqrt(prior.variance_A2), s, rtol=0.1)


def test_jitter_prior_without_jitter_shrinks_everything():
    rng = np.random.default_rng(4)
    bound = rng.uniform(0.2, 3.0, (2000, 2)) * 0.05**2
    prior = jitter_prior(rng.normal(0, np.sqrt(bound)), bound)
    assert np.all(prior.variance_A2 < 0.1 * np.mean(bound))


def test_jitter_prior_keeps_a_jitter_far_above_a_uniform_bound():
    """A defocused probe at high dose: ``v`` nearly the same everywhere and tiny against the
    jitter. The jitter is determined (its estimates' spread is 27× the noise's), so its spread
    must come back and the weights stay near one; a regression of ``ê²`` on ``v`` has no slope
    to fit there and zeroed it on simulated 200 Å defocus data."""
    s = np.array([0.1, 0.08])
    for seed in range(6):  # the regression's slope is noise here: seed 1 gave κ = 1178, s = 0
        rng = np.random.default_rng(seed)
        bound = rng.uniform(0.95, 1.05, (1024, 2)) * 0.003**2  # Å²
        estimate = rng.normal(0, s, (1024, 2)) + rng.normal(0, np.sqrt(2.0 * bound))
        prior = jitter_prior(estimate, bound)
        np.testing.assert_allclose(np.sqrt(prior.variance_A2), s, rtol=0.1)
        assert 1.0 <= prior.information_factor <= 10.0
        # κ ≤ 10: every weight ≥ 0.08² / (0.08² + 10 · 1.05 · 0.003²) = 0.985
        assert np.all(jitter_weights(prior, bound) > 0.98)


def test_jitter_prior_without_information_on_the_factor_keeps_the_typical_one():
    """A defocused probe at a dose where the jitter and the noise are of one size: ``v`` the
    same everywhere, so the data fix ``s² + κ v`` but not ``κ``. The weak prior keeps ``κ`` near
    its typical 2 (here the truth) and the weights near the true posterior's
    ``s² / (s² + 2v) = 0.86``; the likelihood alone ran to the ceiling (κ = 10, weights 0.5)
    on such data and halved a jitter that GD had measured to within its error."""
    s, kappa_true, sd = 0.07, 2.0, 0.02
    true_weight = s**2 / (s**2 + kappa_true * sd**2)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        bound = rng.uniform(0.97, 1.03, (256, 2)) * sd**2  # Å², 16 × 16 positions
        estimate = rng.normal(0, s, (256, 2)) + rng.normal(0, np.sqrt(kappa_true * bound))
        prior = jitter_prior(estimate, bound)
        assert 1.0 <= prior.information_factor <= 4.0
        weights = jitter_weights(prior, bound)
        assert np.all(np.abs(weights - true_weight) < 0.1)


def test_cramer_rao_is_infinite_without_information():
    v = cramer_rao_A2(np.array([[2.0, 0.0]]), 0.5)
    assert v[0, 0] == pytest.approx(0.25 / 4)
    assert np.isinf(v[0, 1])


def test_noise_free_data_are_unaffected(make_simulation):
    sim = make_simulation(ErrorCase.NOISE, scan_shape=(12, 12))
    dataset = dataset_from_simulation(sim)
    short = {"A": 3, "B": 8, "C": 11, "final": 2}
    results = [
        reconstruct(dataset, _config(sim, noise_prior=flag).model_copy(
            update={"schedule": _config(sim).schedule.model_validate(short)}
        ))
        for flag in (True, False)
    ]
    np.testing.assert_array_equal(results[0].positions_final_A, results[1].positions_final_A)


def test_icgd_beats_its_noise_blind_self_at_9000_electrons(make_simulation):
    """Default config on the dose-limited simulation of the module docstring: ≤ 0.095 Å
    (measured 0.083 Å; without the prior 0.105 Å, which the bound rejects)."""
    sim = make_simulation(ErrorCase.NOISE, scan_shape=(20, 20), detector_px=48, dose=1e5,
                          seed=7)
    dataset = dataset_from_simulation(sim)
    truth = dataset.positions_true_A
    result = reconstruct(dataset, _config(sim))
    residual = rms_error_A(result.positions_final_A, truth)
    assert residual <= BOUND_A, residual
    assert residual < 0.8 * rms_error_A(dataset.positions_nominal_A, truth), residual


def test_map_step_walks_the_remainder_to_its_posterior_mean():
    """Oracle of the stage-2 step: GD steps ``r = ê − R`` toward a fixed per-position estimate
    ``ê`` move ``R`` to ``w ê`` (the posterior mean), not to ``ê``; ``w = 1`` is the GD step
    itself and ``w = 0`` returns ``R`` to the raster at once."""
    rng = np.random.default_rng(8)
    estimate = rng.normal(0, 0.2, (50, 2))
    weights = rng.uniform(0, 1, (50, 2))
    current = rng.normal(0, 0.3, (50, 2))
    for _ in range(3):
        current = current + jitter_map_step(current, estimate - current, weights)
    np.testing.assert_allclose(current, weights * estimate, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(jitter_map_step(current, estimate, np.ones((50, 2))), estimate)
    np.testing.assert_array_equal(jitter_map_step(current, estimate, np.zeros((50, 2))), -current)


def _non_affine_rms_A(positions_A, truth_A) -> float:
    """RMS of what an affine map of the truth does not explain in ``positions_A − truth_A``."""
    error = positions_A - truth_A
    centred = np.column_stack([truth_A - truth_A.mean(axis=0), np.ones(len(truth_A))])
    fit, *_ = np.linalg.lstsq(centred, error, rcond=None)
    rest = error - centred @ fit
    return float(np.sqrt(np.mean(np.sum(rest**2, axis=1))))


def test_a_long_stage_2_does_not_walk_the_jitter_away_at_9000_electrons(make_simulation):
    """``stage2_remainder = posterior`` on sharp columns in focus at 1e5 e/Å² (9000 electrons per
    pattern), where one position's Cramér–Rao spread (~0.15 Å) is above the jitter's: a stage
    2 of 300 iterations must leave the part of the error that no affine map explains below the
    nominal raster's, as the posterior mean of a jitter the data barely resolve does. Applied
    in full (``apply``) the unclaimed GD remainder follows the object's fit to the same noise
    and ends above it (measured 0.44 Å, against 0.25 Å nominal and 0.21 Å here)."""
    sim = make_simulation(ErrorCase.MIXTURE, scan_shape=(16, 16), dose=1e5, seed=1,
                          oversample=2, column_sigma_A=0.15)
    dataset = dataset_from_simulation(sim)
    truth = dataset.positions_true_A
    config = _config(sim, stage2_remainder="posterior")
    config = config.model_copy(update={"schedule": config.schedule.model_validate(
        {"A": 50, "B": 350, "C": 350, "final": 0})})
    result = reconstruct(dataset, config)
    nominal = _non_affine_rms_A(dataset.positions_nominal_A, truth)
    at_b = _non_affine_rms_A(result.positions_final_A, truth)
    assert at_b < nominal, (at_b, nominal)
