"""Stage 0 never makes positions worse (issue #11 item 4): right, or declined with a reason.

Ground truth from :func:`icgd_core.simulate.simulate` (analytic MoS2-like phase object, probe
from physics with the simulation's defocus), CI-sized: 20 × 20 scans, 48-pixel detectors.
"Right" is the issue's tolerance: rotation within 0.3°, scale, asymmetry and shear within
0.5 %. Matrices compare with the truth rescaled so that the fast-scan step is right (the only
scale the CoM can give).
"""

from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np
import pytest

from icgd_core.calibration import (
    CalibrationUndetermined,
    SignTrial,
    apply_to_positions,
    calibrate,
    calibrate_com,
    com_maps,
    com_shot_noise,
    fit_affine_parameters,
)
from icgd_core.calibration.jacobian import robust_null_vector, robust_null_vectors
from icgd_core.calibration.sign import resolve_sign
from icgd_core.config import CalibrationConfig, ReconstructionConfig
from icgd_core.simulate import ErrorCase, ScanErrorParams, SimulationParams, simulate
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct

SCAN = (20, 20)
DETECTOR_PX = 48
ROTATION_TOL_DEG = 0.3
RELATIVE_TOL = 0.005
CONFIG = CalibrationConfig()


@functools.cache
def _simulation(case: str, defocus_A: float = 0.0, dose: float | None = None, **errors):
    params = SimulationParams(
        scan_shape=SCAN,
        detector_px=DETECTOR_PX,
        detector_pixel_mrad=1.8975 * 64 / DETECTOR_PX,
        defocus_A=defocus_A,
        dose_e_per_A2=dose,
        errors=ScanErrorParams(**errors),
    )
    sim = simulate(ErrorCase(case), params, np.random.default_rng(11))
    return sim, dataset_from_simulation(sim)


def _calibrate(sim, dataset, *, experiment=True, **overrides):
    exp = sim.params.experiment()
    if overrides:
        exp = exp.model_copy(update=overrides)
    return calibrate(
        dataset.patterns,
        dataset.scan_shape,
        dataset.positions_nominal_A,
        sim.scan_step_A,
        sim.params.pixel_invA,
        CONFIG,
        experiment=exp if experiment else None,
        rng=np.random.default_rng(5),
    )


def _rms(positions: np.ndarray, truth: np.ndarray) -> float:
    error = positions - truth
    error -= error.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


def _truth(sim) -> np.ndarray:
    """The applied affine in the row convention, fast step kept (what calibration can see)."""
    m = sim.errors.matrix.T
    return m / np.linalg.norm(m[1])


def _used_positions(dataset, result) -> np.ndarray:
    nominal = dataset.positions_nominal_A
    return apply_to_positions(nominal, nominal.mean(axis=0), result)


def _assert_right_or_declined(sim, dataset, result) -> None:
    """Applied: within the tolerance; either way, the positions are no worse than nominal."""
    nominal = dataset.positions_nominal_A
    true = dataset.positions_true_A
    used = _used_positions(dataset, result)
    # On main (no ``applied`` attribute) every result counts as applied.
    if getattr(result, "applied", True):
        found = result.decomposition
        want = fit_affine_parameters(_truth(sim))
        rotation_error = (found.rotation_deg - want.rotation_deg + 180.0) % 360.0 - 180.0
        assert abs(rotation_error) < ROTATION_TOL_DEG, (found, want)
        assert found.scale == pytest.approx(want.scale, rel=RELATIVE_TOL), (found, want)
        assert found.asymmetry == pytest.approx(want.asymmetry, abs=RELATIVE_TOL), (found, want)
        assert found.shear == pytest.approx(want.shear, abs=RELATIVE_TOL), (found, want)
    else:
        np.testing.assert_array_equal(used, nominal)
        assert result.reason.startswith("declined")
    assert _rms(used, true) <= _rms(nominal, true) + 1e-3


# --- defocused data: the 180° flip ----------------------------------------------------------


@pytest.mark.parametrize(
    ("case", "defocus_A", "errors"),
    [
        ("rotation", 150.0, {"rotation_deg": 3.0}),
        ("shear", 120.0, {"shear": 0.03}),
    ],
)
def test_defocused_scan_is_right_or_declined(case, defocus_A, errors):
    """At 150 Å defocus main turned a 3° rotation into 178° (iCoM skewness ≈ 0.02)."""
    sim, dataset = _simulation(case, defocus_A, **errors)
    result = _calibrate(sim, dataset)
    _assert_right_or_declined(sim, dataset, result)
    # The ePIE trial tells the signs apart by an order of magnitude in error.
    assert result.sign.rule == "epie_fit"
    trial = result.sign.trial
    assert max(trial.errors) > 5 * min(trial.errors)


def test_a_transposed_detector_is_handled_by_the_trial_too():
    sim, dataset = _simulation("rotation", 150.0, rotation_deg=3.0)
    swapped = dataclasses.replace(dataset, patterns=np.swapaxes(dataset.patterns, 1, 2))
    result = _calibrate(sim, swapped)
    assert result.transpose_detected
    assert result.sign.rule == "epie_fit"
    _assert_right_or_declined(sim, dataset, result)


def test_defocused_scan_without_the_probe_declines():
    """Without the experiment only the iCoM rule is left, which cannot decide out of focus."""
    sim, dataset = _simulation("rotation", 150.0, rotation_deg=3.0)
    result = _calibrate(sim, dataset, experiment=False)
    assert not result.applied
    assert result.sign.rule == "undetermined"
    assert "iCoM skewness" in result.reason
    _assert_right_or_declined(sim, dataset, result)


def test_a_wrong_defocus_sign_declines():
    """With the opposite defocus configured, ``−A`` fits better but its phase is negative."""
    sim, dataset = _simulation("rotation", 150.0, rotation_deg=3.0)
    result = _calibrate(sim, dataset, defocus_A=-150.0)
    assert not result.applied
    assert "experiment.defocus_A" in result.reason
    _assert_right_or_declined(sim, dataset, result)


# --- dose-limited data --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("case", "errors"),
    [("noise", {"jitter_sigma_A": 0.1}), ("rotation", {"rotation_deg": 3.0})],
)
def test_dose_limited_scan_is_right_or_declined(case, errors):
    """Main turned 0.1 Å jitter at 1e5 e/Å² into a 6.6 % stretch and 0.7° rotation."""
    sim, dataset = _simulation(case, dose=1e5, **errors)
    result = _calibrate(sim, dataset)
    _assert_right_or_declined(sim, dataset, result)
    assert result.diagnostics.com_snr is not None  # counted data: the shot noise is known
    if not result.applied:
        assert "uncertainty" in result.reason or "shot noise" in result.reason


# --- clean data still calibrates, and nothing is invented ----------------------------------


@pytest.mark.parametrize(
    ("case", "errors"), [("rotation", {"rotation_deg": 4.0}), ("shear", {"shear": 0.03})]
)
def test_in_focus_known_affine_is_still_corrected(case, errors):
    sim, dataset = _simulation(case, **errors)
    result = _calibrate(sim, dataset)
    assert result.applied, result.reason
    assert result.sign.rule == "phase_positivity"  # in focus the fits of ±A are alike
    _assert_right_or_declined(sim, dataset, result)
    used = _used_positions(dataset, result)
    assert _rms(used, dataset.positions_true_A) < 0.2 * _rms(
        dataset.positions_nominal_A, dataset.positions_true_A
    )


@pytest.mark.parametrize(("defocus_A", "dose"), [(0.0, None), (0.0, 1e5), (150.0, None)])
def test_no_error_is_not_invented(defocus_A, dose):
    sim, dataset = _simulation("none", defocus_A, dose)
    result = _calibrate(sim, dataset)
    if result.applied:  # then only as (almost) the identity
        params = result.decomposition
        assert abs(params.rotation_deg) < 0.05
        assert abs(params.asymmetry) < RELATIVE_TOL
        assert abs(params.shear) < RELATIVE_TOL
        assert result.diagnostics.correction_rms_A < 0.01
    used = _used_positions(dataset, result)
    assert _rms(used, dataset.positions_true_A) < 0.01


# --- the record -----------------------------------------------------------------------------


def test_the_decision_is_recorded_and_json_ready():
    sim, dataset = _simulation("noise", dose=1e5, jitter_sigma_A=0.1)
    result = _calibrate(sim, dataset)
    summary = json.loads(json.dumps(result.as_dict(), allow_nan=False))
    assert summary["applied"] is result.applied
    assert summary["reason"] == result.reason
    assert set(summary["uncertainty"]) >= {
        "rotation_deg",
        "stretch_y_percent",
        "shear_percent",
        "position_rms_A",
    }
    assert summary["sign"]["rule"] in ("epie_fit", "phase_positivity", "undetermined")
    assert summary["diagnostics"]["com_snr"] > 0
    want = result.matrix if result.applied else np.eye(2)
    np.testing.assert_array_equal(result.applied_matrix, want)


def _tiny_config(sim) -> ReconstructionConfig:
    data = json.loads(sim.to_config().model_dump_json())
    data["schedule"] = {"A": 1, "B": 1, "C": 1, "final": 1}
    data["engine"]["workers"] = 1
    return ReconstructionConfig.model_validate(data)


def test_workflow_keeps_the_nominal_raster_when_declined():
    sim, dataset = _simulation("noise", dose=1e5, jitter_sigma_A=0.1)
    result = reconstruct(dataset, _tiny_config(sim))
    record = result.calibration
    assert record["applied"] is False
    assert record["reason"].startswith("declined")
    np.testing.assert_array_equal(result.positions_calibrated_A, dataset.positions_nominal_A)
    json.dumps(record, allow_nan=False)


def test_workflow_records_data_that_cannot_be_calibrated():
    """Flat patterns raise CalibrationUndetermined; the workflow keeps nominal and says why."""
    sim, dataset = _simulation("none")
    flat = dataset.patterns.mean(axis=0, keepdims=True)
    vacuum = dataclasses.replace(dataset, patterns=np.repeat(flat, len(dataset.patterns), 0))
    with pytest.raises(CalibrationUndetermined, match="does not vary"):
        _calibrate(sim, vacuum)
    result = reconstruct(vacuum, _tiny_config(sim))
    assert result.calibration["applied"] is False
    assert "does not vary" in result.calibration["reason"]
    np.testing.assert_array_equal(result.positions_calibrated_A, dataset.positions_nominal_A)


# --- the parts ------------------------------------------------------------------------------


def test_com_shot_noise_matches_poisson_draws():
    sim, dataset = _simulation("none")
    pattern = np.asarray(dataset.patterns[0], dtype=np.float64) * 2000.0
    rng = np.random.default_rng(3)
    draws = rng.poisson(np.broadcast_to(pattern, (400, *pattern.shape))).astype(np.float32)
    com = com_maps(draws, (20, 20), sim.params.pixel_invA)
    predicted = com_shot_noise(draws, (20, 20), sim.params.pixel_invA)
    measured = float(np.sqrt(np.mean(np.var(com.reshape(-1, 2), axis=0))))
    assert predicted == pytest.approx(measured, rel=0.1)
    assert com_shot_noise(dataset.patterns, SCAN, sim.params.pixel_invA) is None  # not counted


def test_batched_robust_fit_equals_the_single_one():
    rows = np.random.default_rng(0).normal(size=(300, 4)) * [1.0, 1.0, 1.0, 0.01]
    rows[::17] *= 30.0  # outliers, for the reweighting to act on
    counts = np.random.default_rng(1).integers(0, 3, size=(5, 300))
    batched = robust_null_vectors(rows, counts)
    for b, c in zip(batched, counts, strict=True):
        single = robust_null_vector(np.repeat(rows, c, axis=0)).inverse
        np.testing.assert_allclose(b * np.sign(np.sum(b * single)), single, atol=1e-10)


@pytest.mark.parametrize(
    ("icom", "trial", "sign", "rule"),
    [
        (0.9, None, 1, "icom_skewness"),
        (-0.9, None, -1, "icom_skewness"),
        (0.05, None, 0, "undetermined"),
        (0.0, SignTrial((0.001, 0.02), (1.5, 0.2), 4, 256), 1, "epie_fit"),
        (0.0, SignTrial((0.02, 0.001), (0.2, 1.5), 4, 256), -1, "epie_fit"),
        (0.0, SignTrial((0.02, 0.001), (0.2, -1.5), 4, 256), 0, "undetermined"),
        (0.9, SignTrial((0.010, 0.0101), (-1.5, 1.5), 4, 256), -1, "phase_positivity"),
        (0.9, SignTrial((0.010, 0.0101), (0.4, 0.5), 4, 256), 0, "undetermined"),
    ],
)
def test_sign_rules(icom, trial, sign, rule):
    evidence = resolve_sign(icom, trial)
    assert (evidence.sign, evidence.rule) == (sign, rule)
    assert bool(evidence.reason) is (sign == 0)


def test_com_only_calibration_reports_its_uncertainty():
    sim, dataset = _simulation("rotation", rotation_deg=4.0)
    com = com_maps(dataset.patterns, SCAN, sim.params.pixel_invA)
    result = calibrate_com(com, dataset.positions_nominal_A, sim.scan_step_A, CONFIG.method)
    assert result.applied
    assert result.sign.rule == "icom_skewness"
    assert 0 < result.uncertainty.rotation_deg < 0.05
    assert result.uncertainty.n_replicates == 100
    assert result.uncertainty.failed_fraction == 0
