"""Stage 0 geometric calibration: recover a known scan affine from simulated in-focus data.

Ground truth: a MoS2-like phase object (Gaussian columns on a hexagonal 3.16 Å lattice,
Mo on the lattice sites and S2 at a third of the long diagonal, 1.82 Å away), evaluated
analytically at affine-transformed scan positions, times the 80 keV / 30 mrad probe of
``icgd_core.physics.make_probe``; patterns ``|FFT|²``. The specification (issue 3): rotation
within 0.2°, scale, asymmetry and shear within 0.5 %. Matrices are in the row convention
``offsets_true = offsets_nominal @ M`` and keep the fast-scan step right (Ning's
assumption, the only scale the CoM can give).
"""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from icgd_core.calibration import (
    AffineParameters,
    CalibrationError,
    PatternLayout,
    apply_to_patterns,
    apply_to_positions,
    calibrate,
    calibrate_com,
    com_maps,
    compose_affine,
    decompose_affine,
    fit_affine_parameters,
)
from icgd_core.config import CalibrationConfig, CalibrationMethod
from icgd_core.physics import Aberrations, make_probe, real_space_pixel_A

ENERGY_EV = 80_000.0
SEMIANGLE_MRAD = 30.0
WINDOW_PX = 48
PIXEL_INVA = 0.0606  # detector edge at 1.45 1/Å, twice the 0.72 1/Å bright-field radius
STEP_A = 0.3
SCAN = (28, 28)
LATTICE_A = 3.16

ROTATION_TOL_DEG = 0.2
RELATIVE_TOL = 0.005

JACOBIAN = CalibrationConfig(method=CalibrationMethod.JACOBIAN)
FOURIER = CalibrationConfig(method=CalibrationMethod.FOURIER)


def _rotation(deg: float) -> np.ndarray:
    """PtychoShelves' rotation block ``[[cos, sin], [−sin, cos]]`` (row vectors (y, x))."""
    t = math.radians(deg)
    return np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]])


def _truth(rotation_deg: float, slow_scale: float = 1.0, shear: float = 0.0) -> np.ndarray:
    """Slow-axis (y) scale, then shear ``y += shear · x``, then rotation; fast step kept."""
    m = np.diag([slow_scale, 1.0]) @ np.array([[1.0, 0.0], [shear, 1.0]]) @ _rotation(rotation_deg)
    return m / np.linalg.norm(m[1])


CASES = {
    "rotation 10°": _truth(10.0),
    "slow scale −5 %, rotation −6°": _truth(-6.0, slow_scale=0.95),
    "shear 3 %, slow scale +5 %, rotation 4°": _truth(4.0, slow_scale=1.05, shear=0.03),
    "rotation 177°, slow scale −3 %": _truth(177.0, slow_scale=0.97),
}


def _raster(shape: tuple[int, int], step_A: float, rotation_deg: float = 0.0) -> np.ndarray:
    iy, ix = np.divmod(np.arange(shape[0] * shape[1]), shape[1])
    return np.stack([iy, ix], axis=1) * step_A @ _rotation(rotation_deg)


def _apply(nominal: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    centre = nominal.mean(axis=0)
    return centre + (nominal - centre) @ matrix


def _lattice_sites(points_A: np.ndarray, lattice_rotation_deg: float):
    """Offsets ``(..., 9, 2)`` from each point to the nearby Mo sites, and the basis matrix."""
    t = math.radians(lattice_rotation_deg)
    basis = (
        LATTICE_A
        * np.array(
            [[math.sin(t), math.cos(t)], [math.sin(t + math.pi / 3), math.cos(t + math.pi / 3)]]
        ).T
    )  # columns a1, a2 in (y, x)
    frac = points_A @ np.linalg.inv(basis).T
    images = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], dtype=np.float64)
    return frac, basis, images


def _phase(points_A: np.ndarray, lattice_rotation_deg: float = 7.0) -> np.ndarray:
    """Projected phase (rad): Mo columns 0.8 rad, S2 columns 0.5 rad, Gaussian σ 0.4 Å."""
    frac, basis, images = _lattice_sites(points_A, lattice_rotation_deg)
    phase = np.zeros(points_A.shape[:-1])
    for site, amplitude in (((0.0, 0.0), 0.8), ((1 / 3, 1 / 3), 0.5)):
        f = frac - np.asarray(site)
        f -= np.round(f)
        for image in images:
            d = (f + image) @ basis.T
            phase += amplitude * np.exp(-np.sum(d**2, axis=-1) / (2 * 0.4**2))
    return phase


def _analytic_com(points_A: np.ndarray, lattice_rotation_deg: float) -> np.ndarray:
    """``∇Φ/2π`` (1/Å) of a probe-smoothed lattice phase (Gaussians of σ 0.6 Å)."""
    frac, basis, images = _lattice_sites(points_A, lattice_rotation_deg)
    grad = np.zeros(points_A.shape)
    for site, amplitude in (((0.0, 0.0), 0.8), ((1 / 3, 1 / 3), 0.5)):
        f = frac - np.asarray(site)
        f -= np.round(f)
        for image in images:
            d = (f + image) @ basis.T  # point minus column, Å
            g = amplitude * np.exp(-np.sum(d**2, axis=-1) / (2 * 0.6**2))
            grad -= d / 0.6**2 * g[..., None]
    return grad / (2 * np.pi)


@functools.cache
def _probe() -> np.ndarray:
    return make_probe(WINDOW_PX, ENERGY_EV, SEMIANGLE_MRAD, PIXEL_INVA, Aberrations())


@functools.cache
def _simulated(case: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Patterns ``(N, K, K)`` float32 (zero frequency at (0, 0)), nominal and true positions."""
    nominal = _raster(SCAN, STEP_A)
    true = _apply(nominal, CASES[case])
    dx = real_space_pixel_A(WINDOW_PX, PIXEL_INVA)
    offsets = (np.arange(WINDOW_PX) - WINDOW_PX // 2) * dx
    window = np.stack(np.meshgrid(offsets, offsets, indexing="ij"), axis=-1)
    patterns = np.empty((len(true), WINDOW_PX, WINDOW_PX), dtype=np.float32)
    for start in range(0, len(true), 128):
        points = true[start : start + 128, None, None, :] + window
        exit_wave = _probe() * np.exp(1j * _phase(points))
        patterns[start : start + 128] = np.abs(np.fft.fft2(exit_wave, norm="ortho")) ** 2
    patterns.setflags(write=False)
    return patterns, nominal, true


def _assert_recovers(found: AffineParameters, truth: np.ndarray) -> None:
    want = decompose_affine(truth)
    rotation_error = (found.rotation_deg - want.rotation_deg + 180.0) % 360.0 - 180.0
    assert abs(rotation_error) < ROTATION_TOL_DEG, (found, want)
    assert found.scale == pytest.approx(want.scale, rel=RELATIVE_TOL), (found, want)
    assert found.asymmetry == pytest.approx(want.asymmetry, abs=RELATIVE_TOL), (found, want)
    assert found.shear == pytest.approx(want.shear, abs=RELATIVE_TOL), (found, want)


# --- decomposition -------------------------------------------------------------------------


def test_compose_is_the_ptychoshelves_product():
    assert compose_affine(AffineParameters(2.0, 0.0, 90.0, 0.0)) == pytest.approx(
        np.array([[0.0, 2.0], [-2.0, 0.0]]), abs=1e-15
    )
    assert compose_affine(AffineParameters(1.0, 0.1, 0.0, 0.0)) == pytest.approx(
        np.diag([1.05, 0.95])
    )
    assert compose_affine(AffineParameters(1.0, 0.0, 0.0, 45.0)) == pytest.approx(
        np.array([[1.0, 0.0], [1.0, 1.0]])
    )
    assert AffineParameters(1.0, 0.0, 0.0, math.degrees(math.atan(0.03))).shear == pytest.approx(
        0.03
    )


@settings(max_examples=300, deadline=None)
@given(
    scale=st.floats(0.5, 2.0),
    asymmetry=st.floats(-0.5, 0.5),
    rotation_deg=st.floats(-180.0, 180.0),
    shear_deg=st.floats(-30.0, 30.0),
)
def test_matrix_to_parameters_to_matrix_is_exact(scale, asymmetry, rotation_deg, shear_deg):
    matrix = compose_affine(AffineParameters(scale, asymmetry, rotation_deg, shear_deg))
    again = compose_affine(decompose_affine(matrix))
    np.testing.assert_allclose(again, matrix, rtol=0, atol=1e-12 * np.abs(matrix).max())


@settings(max_examples=300, deadline=None)
@given(
    scale=st.floats(0.5, 2.0),
    asymmetry=st.floats(-0.2, 0.2),
    rotation_deg=st.floats(-30.0, 30.0) | st.floats(150.0, 180.0) | st.floats(-180.0, -150.0),
    shear_deg=st.floats(-10.0, 10.0),
)
def test_scan_like_parameters_round_trip(scale, asymmetry, rotation_deg, shear_deg):
    params = AffineParameters(scale, asymmetry, rotation_deg, shear_deg)
    found = decompose_affine(compose_affine(params))
    assert found.scale == pytest.approx(scale, abs=1e-9)
    assert found.asymmetry == pytest.approx(asymmetry, abs=1e-9)
    assert (found.rotation_deg - rotation_deg + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-7)
    assert found.shear_deg == pytest.approx(shear_deg, abs=1e-7)


def test_decompose_rejects_a_mirror_and_garbage():
    with pytest.raises(ValueError, match="transpose"):
        decompose_affine(np.array([[0.0, 1.0], [1.0, 0.0]]))
    with pytest.raises(ValueError, match="transpose"):
        fit_affine_parameters(np.array([[0.0, 1.0], [1.0, 0.0]]))
    with pytest.raises(ValueError, match="2×2"):
        decompose_affine(np.array([[1.0, np.nan], [0.0, 1.0]]))


def _polar_distance(matrix: np.ndarray) -> float:
    """Distance to ``sqrt(det) · U`` (U the polar rotation), itself a member of the family."""
    u, _, vt = np.linalg.svd(matrix)
    return float(np.linalg.norm(math.sqrt(np.linalg.det(matrix)) * u @ vt - matrix))


def test_beside_the_fold_the_nearest_member_is_fitted():
    """A 3 % shear before a 135° rotation is outside the family (2 % away); fit the nearest."""
    matrix = _truth(135.0, shear=-0.03)
    with pytest.raises(ValueError, match="fold"):
        decompose_affine(matrix)
    nearest = compose_affine(fit_affine_parameters(matrix))
    assert np.linalg.norm(nearest - matrix) <= _polar_distance(matrix)
    exact = _truth(10.0, shear=0.03)
    assert fit_affine_parameters(exact) == decompose_affine(exact)


# --- centre of mass ------------------------------------------------------------------------


def test_com_of_single_pixels_in_both_layouts_and_the_mask():
    k = 16
    patterns = np.zeros((6, k, k), dtype=np.float32)
    pixels = [(1, 2), (k - 1, 3), (5, k - 4), (0, 0), (2, 7), (k - 6, k - 2)]
    for n, (i, j) in enumerate(pixels):
        patterns[n, i, j] = 3.0
        patterns[n, 0, 0] += 1.0  # zero frequency in the numpy layout
    freq = np.fft.fftfreq(k) * k * 0.05
    com = com_maps(patterns, (2, 3), 0.05)
    want = np.array([[freq[i], freq[j]] for i, j in pixels]) * 3.0 / 4.0
    np.testing.assert_allclose(com.reshape(-1, 2), want, atol=1e-12)
    shifted = np.fft.fftshift(patterns, axes=(1, 2))
    np.testing.assert_allclose(
        com_maps(shifted, (2, 3), 0.05, layout=PatternLayout.DETECTOR), com, atol=1e-12
    )
    np.testing.assert_allclose(com_maps(patterns.reshape(2, 3, k, k), (2, 3), 0.05), com)
    masked = com_maps(patterns, (2, 3), 0.05, mask_radius_invA=0.05 * 3.5)
    inside = [math.hypot(freq[i], freq[j]) <= 0.05 * 3.5 for i, j in pixels]
    np.testing.assert_allclose(
        masked.reshape(-1, 2), np.where(np.array(inside)[:, None], want, 0.0), atol=1e-12
    )


def test_com_names_an_empty_pattern():
    patterns = np.ones((6, 8, 8), dtype=np.float32)
    patterns[4] = 0.0
    with pytest.raises(ValueError, match=r"pattern 4 \(iy=1, ix=1\)"):
        com_maps(patterns, (2, 3), 0.05)
    with pytest.raises(ValueError, match="N = Ny·Nx = 4"):
        com_maps(patterns, (2, 2), 0.05)


# --- exact gradient fields (fast, many affines) --------------------------------------------


@settings(max_examples=100, deadline=None)
@given(
    rotation_deg=st.floats(-180.0, 180.0),
    slow_scale=st.floats(0.9, 1.1),
    shear=st.floats(-0.05, 0.05),
    lattice_rotation_deg=st.floats(0.0, 60.0),
    nominal_rotation_deg=st.floats(-30.0, 30.0),
    transposed=st.booleans(),
)
def test_exact_gradient_fields_give_the_affine(
    rotation_deg, slow_scale, shear, lattice_rotation_deg, nominal_rotation_deg, transposed
):
    """Any affine, sign and handedness, and a nominal raster that is itself rotated."""
    nominal = _raster(SCAN, STEP_A, nominal_rotation_deg)
    truth = _truth(rotation_deg, slow_scale, shear)
    truth /= np.linalg.norm((nominal[1] - nominal[0]) @ truth) / STEP_A  # fast step right
    com = _analytic_com(_apply(nominal, truth), lattice_rotation_deg).reshape(*SCAN, 2)
    if transposed:
        com = com[..., ::-1]
    result = calibrate_com(com, nominal, STEP_A, CalibrationMethod.JACOBIAN)
    assert result.transpose_detected is transposed
    # An exact gradient field: only the Hann window's edges limit the fit. (The matrix, not
    # the parameters: next to the fold at ±45°, ±135° those are ill-conditioned.)
    np.testing.assert_allclose(result.matrix, truth, atol=1e-3)
    misfit = result.diagnostics.decomposition_misfit
    nearest = compose_affine(result.decomposition)
    np.testing.assert_allclose(nearest, result.matrix, atol=max(misfit, 1e-12) * 1.01)
    assert np.linalg.norm(nearest - result.matrix) <= _polar_distance(result.matrix) + 1e-12


def test_isotropic_scale_is_invisible_and_the_fast_step_is_kept():
    """Ning's assumption: the result is the truth rescaled so the fast step is right."""
    truth = 1.04 * _rotation(5.0)
    nominal = _raster(SCAN, STEP_A)
    com = _analytic_com(_apply(nominal, truth), 7.0).reshape(*SCAN, 2)
    result = calibrate_com(com, nominal, STEP_A, CalibrationMethod.JACOBIAN)
    np.testing.assert_allclose(result.matrix, truth / 1.04, atol=1e-3)
    assert result.decomposition.scale == pytest.approx(1.0, abs=1e-3)


# --- simulated diffraction patterns --------------------------------------------------------


@pytest.mark.parametrize("case", list(CASES))
def test_jacobian_recovers_the_affine_from_patterns(case):
    patterns, nominal, true = _simulated(case)
    result = calibrate(patterns, SCAN, nominal, STEP_A, PIXEL_INVA, JACOBIAN)
    assert not result.transpose_detected
    _assert_recovers(result.decomposition, CASES[case])
    # In positions: 0.2° and 0.5 % over the 5.7 Å half-diagonal of the scan is 0.03 Å.
    calibrated = apply_to_positions(nominal, nominal.mean(axis=0), result)
    rms = np.sqrt(np.mean(np.sum((calibrated - true) ** 2, axis=1)))
    rms_nominal = np.sqrt(np.mean(np.sum((nominal - true) ** 2, axis=1)))
    assert rms < 0.03 < rms_nominal
    assert result.diagnostics.curl_ratio < 0.05
    assert result.diagnostics.icom_skewness > 0.3


def test_transposed_detector_is_detected_and_corrected():
    case = "shear 3 %, slow scale +5 %, rotation 4°"
    patterns, nominal, _ = _simulated(case)
    transposed = np.swapaxes(patterns, 1, 2)
    result = calibrate(transposed, SCAN, nominal, STEP_A, PIXEL_INVA, JACOBIAN)
    assert result.transpose_detected
    assert result.applied, result.reason
    assert "data.detector_transform = 'transpose'" in result.reason  # the setting to make
    _assert_recovers(result.decomposition, CASES[case])
    corrected = apply_to_patterns(transposed, result)
    np.testing.assert_array_equal(corrected, patterns)
    assert corrected.flags.c_contiguous
    again = calibrate(corrected, SCAN, nominal, STEP_A, PIXEL_INVA, JACOBIAN)
    assert not again.transpose_detected
    assert apply_to_patterns(corrected, again) is corrected
    np.testing.assert_allclose(again.matrix, result.matrix, atol=1e-9)


def test_fourier_and_jacobian_agree_on_a_clean_case():
    case = "slow scale −5 %, rotation −6°"
    patterns, nominal, _ = _simulated(case)
    jacobian = calibrate(patterns, SCAN, nominal, STEP_A, PIXEL_INVA, JACOBIAN)
    fourier = calibrate(patterns, SCAN, nominal, STEP_A, PIXEL_INVA, FOURIER)
    assert fourier.diagnostics.method is CalibrationMethod.FOURIER
    _assert_recovers(fourier.decomposition, CASES[case])
    _assert_recovers(fourier.decomposition, jacobian.matrix)
    transposed = calibrate(np.swapaxes(patterns, 1, 2), SCAN, nominal, STEP_A, PIXEL_INVA, FOURIER)
    assert transposed.transpose_detected
    np.testing.assert_allclose(transposed.matrix, fourier.matrix, atol=1e-6)


def test_result_serialises_and_is_read_only():
    patterns, nominal, _ = _simulated("rotation 10°")
    result = calibrate(patterns, SCAN, nominal, STEP_A, PIXEL_INVA, JACOBIAN)
    summary = json.loads(json.dumps(result.as_dict()))
    np.testing.assert_array_equal(np.array(summary["matrix"]), result.matrix)
    assert summary["diagnostics"]["method"] == "jacobian"
    assert summary["transpose_detected"] is False
    with pytest.raises(ValueError, match="read-only"):
        result.matrix[0, 0] = 2.0


# --- data that cannot be calibrated ----------------------------------------------------------


def test_vacuum_is_refused():
    probe_only = np.abs(np.fft.fft2(_probe(), norm="ortho")) ** 2
    patterns = np.broadcast_to(
        probe_only.astype(np.float32), (SCAN[0] * SCAN[1], *probe_only.shape)
    )
    with pytest.raises(CalibrationError, match="does not vary"):
        calibrate(patterns, SCAN, _raster(SCAN, STEP_A), STEP_A, PIXEL_INVA, JACOBIAN)


@pytest.mark.parametrize("method", list(CalibrationMethod))
def test_a_random_field_is_refused(method):
    com = np.random.default_rng(7).normal(scale=0.01, size=(16, 16, 2))
    with pytest.raises(CalibrationError):
        calibrate_com(com, _raster((16, 16), STEP_A), STEP_A, method)


def test_bad_geometry_is_named():
    patterns, nominal, _ = _simulated("rotation 10°")
    with pytest.raises(CalibrationError, match="positions_nominal_A"):
        calibrate(patterns, SCAN, nominal[:-1], STEP_A, PIXEL_INVA, JACOBIAN)
    with pytest.raises(CalibrationError, match="scan_step_A"):
        calibrate(patterns, SCAN, nominal, 0.25, PIXEL_INVA, JACOBIAN)
    shuffled = nominal[np.random.default_rng(3).permutation(len(nominal))]
    with pytest.raises(CalibrationError, match="not an affine raster"):
        calibrate(patterns, SCAN, shuffled, STEP_A, PIXEL_INVA, JACOBIAN)
    with pytest.raises(CalibrationError, match="scan_shape"):
        calibrate(patterns, (4, 4), nominal[:16], STEP_A, PIXEL_INVA, JACOBIAN)
    with pytest.raises(CalibrationError, match="Ny·Nx = 756"):
        calibrate(patterns, (28, 27), _raster((28, 27), STEP_A), STEP_A, PIXEL_INVA, JACOBIAN)


def test_apply_to_positions_keeps_the_centre():
    result = calibrate_com(
        _analytic_com(_apply(_raster(SCAN, STEP_A), _truth(3.0)), 7.0).reshape(*SCAN, 2),
        _raster(SCAN, STEP_A),
        STEP_A,
        CalibrationMethod.JACOBIAN,
    )
    positions = np.array([[1.0, 2.0], [4.0, -1.0], [0.5, 0.5]])
    centre = np.array([1.0, 2.0])
    moved = apply_to_positions(positions, centre, result)
    np.testing.assert_allclose(moved[0], centre)
    np.testing.assert_allclose(moved - centre, (positions - centre) @ result.matrix)
    with pytest.raises(ValueError, match="centre_A"):
        apply_to_positions(positions, np.zeros(3), result)
