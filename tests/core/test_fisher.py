"""Oracle tests of the Poisson Fisher information and Cramér–Rao bounds (icgd_core.analysis.fisher).

- ∂λ/∂r against central finite differences of the forward model (window = detector, and a
  window twice as fine as the detector), and λ against the engine's own forward model;
- analytic cases: a Gaussian amplitude object under a Gaussian probe (rank-one information
  ``λ_tot · 4 d dᵀ / S²``), a pure phase ramp (no information), the 1/dose scaling of the bound,
  the affine bound of uniform information on a raster (closed form, 1/N);
- Monte Carlo: the ML estimate of one position from Poisson counts reaches the bound.
"""

import numpy as np
import pytest

from icgd_core.analysis import (
    affine_bound,
    affine_fisher,
    counts_and_derivatives,
    dose_scale,
    expected_counts,
    position_crb,
    position_fisher,
    rms_position_bound_A,
    scan_bound,
)
from icgd_core.config import (
    EngineConfig,
    ExperimentConfig,
    ReconstructionConfig,
    check_geometry,
)
from icgd_core.engine import EngineState, EpiePlan, epie_iteration
from icgd_core.io import raster_positions
from icgd_core.physics import Aberrations, detector_pixel_invA, make_probe, real_space_pixel_A
from icgd_core.simulate import CrystalParams, transmission

ENERGY_EV = 80e3
DETECTOR_PX = 24
PIXEL_INVA = detector_pixel_invA(ENERGY_EV, pixel_mrad=1.8975 * 64 / DETECTOR_PX)


def _setup(upsample: int = 1, *, defocus_A: float = 40.0, margin_px: int = 12,
           column_sigma_A: float = 0.35):
    """A MoS2-like phase object on a grid around the origin and a 30 mrad probe."""
    kw = DETECTOR_PX * upsample
    dx = real_space_pixel_A(kw, PIXEL_INVA)
    probe = make_probe(kw, ENERGY_EV, 30.0, PIXEL_INVA, Aberrations(C10_A=-defocus_A))
    side = kw + 2 * margin_px * upsample
    origin = np.full(2, -(side // 2) * dx)
    iy, ix = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    points = np.stack([iy, ix], axis=-1) * dx + origin
    obj = transmission(points, CrystalParams(column_sigma_A=column_sigma_A))
    return obj.astype(np.complex128), probe.astype(np.complex128), origin, dx


def _readonly(*arrays):
    for a in arrays:
        a.flags.writeable = False
    return arrays


@pytest.mark.parametrize("upsample", [1, 2])
def test_derivative_matches_central_differences(upsample):
    obj, probe, origin, dx = _setup(upsample)
    rng = np.random.default_rng(3)
    positions = rng.uniform(-1.5, 1.5, (4, 2))
    _readonly(obj, probe, origin, positions)
    kw = dict(dose_scale=1e3, detector_px=DETECTOR_PX)
    counts, slopes = counts_and_derivatives(obj, probe, positions, origin, dx, **kw)
    assert counts.shape == (4, DETECTOR_PX, DETECTOR_PX)
    assert slopes.shape == (4, 2, DETECTOR_PX, DETECTOR_PX)
    h = 1e-5  # Å
    for axis in range(2):
        step = np.zeros(2)
        step[axis] = h
        central = (expected_counts(obj, probe, positions + step, origin, dx, **kw)
                   - expected_counts(obj, probe, positions - step, origin, dx, **kw)) / (2 * h)
        scale = np.abs(slopes[:, axis]).max()
        assert np.abs(central - slopes[:, axis]).max() < 1e-7 * scale
    # The Fisher matrix is Σ ∂λ ∂λᵀ / λ of those derivatives.
    fisher = position_fisher(obj, probe, positions, origin, dx, **kw)
    direct = np.einsum("napq,nbpq->nab", slopes, slopes / counts[:, None])
    np.testing.assert_allclose(fisher, direct, rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(fisher) > 0)


@pytest.mark.parametrize("upsample", [1, 2])
def test_counts_are_the_engine_forward_model(upsample):
    """Patterns made by expected_counts leave the engine (same window, same sub-pixel shift, the
    detector's frequencies of a finer window) with zero error."""
    obj, probe, origin, dx = _setup(upsample)
    positions = np.random.default_rng(4).uniform(-2.0, 2.0, (6, 2))
    counts = expected_counts(obj, probe, positions, origin, dx, detector_px=DETECTOR_PX)
    state = EngineState(object=obj, probe=probe, positions_A=positions, object_origin_A=origin,
                        pixel_size_A=dx)
    engine = EngineConfig(precision="complex128", noise_model="amplitude", upsample=upsample)
    experiment = ExperimentConfig(energy_eV=ENERGY_EV, semiangle_mrad=30.0,
                                  detector_pixel_invA=PIXEL_INVA, scan_step_A=1.0)
    geometry = check_geometry(ReconstructionConfig(experiment=experiment, engine=engine),
                              (DETECTOR_PX, DETECTOR_PX))
    assert geometry.pixel_size_A == pytest.approx(dx)
    plan = EpiePlan(counts, engine, geometry=geometry)
    result = epie_iteration(plan, state, rng=np.random.default_rng(0), update_object=False,
                            update_probe=False, position_step=None)
    assert result.error < 1e-24


def test_dose_scale_counts_electrons():
    """A pure phase object on the whole window keeps every electron (Parseval)."""
    obj, probe, origin, dx = _setup()
    probe = 3.0 * probe
    scale = dose_scale(probe, 900.0)
    counts = expected_counts(obj, probe, np.zeros((2, 2)), origin, dx, dose_scale=scale)
    np.testing.assert_allclose(counts.sum(axis=(1, 2)), 900.0, rtol=1e-10)
    with pytest.raises(ValueError, match="electrons_per_position"):
        dose_scale(probe, 0.0)


def _gaussian_case(sigma_probe_px: float, sigma_object_px: float, kw: int = 48):
    """Real Gaussian probe, Gaussian amplitude object centred on object pixel ``(c, c)``."""
    j = np.arange(kw) - kw // 2
    probe = np.exp(-(j[:, None] ** 2 + j[None, :] ** 2) / (2 * sigma_probe_px**2))
    probe = (probe / np.sqrt(np.sum(probe**2))).astype(np.complex128)
    side = 2 * kw
    c = side // 2
    i = np.arange(side) - c
    obj = np.exp(-(i[:, None] ** 2 + i[None, :] ** 2) / (2 * sigma_object_px**2))
    return probe, obj.astype(np.complex128), c


def test_gaussian_object_has_analytic_fisher_information():
    """ψ = P(x − r) a(x) is a Gaussian whose modulus spectrum only scales with r: λ_k = λ_tot(r)
    g_k, so F = ∇λ_tot ∇λ_totᵀ / λ_tot with λ_tot = D σo²/S · exp(−|d|²/S), S = σp² + σo²:
    F = λ_tot · 4 d dᵀ / S² (rank one: no bound across d)."""
    sp, so = 3.0, 4.0  # px
    probe, obj, c = _gaussian_case(sp, so)
    pixel = 0.5  # Å
    origin = np.zeros(2)
    d_px = np.array([[1.3, -0.7], [2.1, 0.4], [-0.6, -1.9]])
    positions = (c + d_px) * pixel
    dose = 5e3
    fisher = position_fisher(obj, probe, positions, origin, pixel, dose_scale=dose)
    s = sp**2 + so**2
    total = dose * so**2 / s * np.exp(-np.sum(d_px**2, axis=1) / s)
    counts = expected_counts(obj, probe, positions, origin, pixel, dose_scale=dose)
    np.testing.assert_allclose(counts.sum(axis=(1, 2)), total, rtol=1e-9)
    expected = total[:, None, None] * 4 * d_px[:, :, None] * d_px[:, None, :] / s**2 / pixel**2
    np.testing.assert_allclose(fisher, expected, rtol=1e-7, atol=1e-9 * np.abs(expected).max())
    assert np.all(np.isinf(position_crb(fisher)))


def test_phase_ramp_carries_no_position_information():
    """Under a pure phase ramp (on the window's frequency grid) a shift only moves the phase:
    λ does not depend on the position."""
    obj, probe, origin, dx = _setup()
    side = obj.shape[0]
    i = np.arange(side)
    ramp = np.exp(2j * np.pi * (3 * i[:, None] + 2 * i[None, :]) / DETECTOR_PX)
    positions = np.random.default_rng(5).uniform(-1.0, 1.0, (3, 2))
    fisher = position_fisher(ramp, probe, positions, origin, dx, dose_scale=1e4)
    reference = position_fisher(obj, probe, positions, origin, dx, dose_scale=1e4)
    assert np.abs(fisher).max() < 1e-18 * np.abs(reference).max()


def test_bound_scales_as_one_over_dose():
    obj, probe, origin, dx = _setup()
    positions = np.random.default_rng(6).uniform(-1.0, 1.0, (5, 2))
    crb = [position_crb(position_fisher(obj, probe, positions, origin, dx, dose_scale=d))
           for d in (1e3, 1e5)]
    np.testing.assert_allclose(crb[1] * 1e5, crb[0] * 1e3, rtol=1e-10)
    rms = [rms_position_bound_A(position_fisher(obj, probe, positions, origin, dx,
                                                dose_scale=d)) for d in (1e3, 4e3)]
    np.testing.assert_allclose(rms[0] / rms[1], 2.0, rtol=1e-10)


def test_affine_bound_of_uniform_information_on_a_raster():
    """F_i = f I: var t = 1/(N f); var M11 = 1/(f Σ s_y²), var M22 = 1/(f Σ s_x²), so rotation
    and scale both have variance (1/(f Σ s_y²) + 1/(f Σ s_x²)) / 4."""
    f = 400.0  # 1/Å²
    nominal = raster_positions((6, 9), 0.3, centre_A=(1.0, -2.0))
    n = nominal.shape[0]
    fisher = np.broadcast_to(f * np.eye(2), (n, 2, 2)).copy()
    s = nominal - nominal.mean(axis=0)
    bound = affine_bound(fisher, nominal)
    var = (1 / (f * np.sum(s[:, 0] ** 2)) + 1 / (f * np.sum(s[:, 1] ** 2))) / 4
    np.testing.assert_allclose(bound.rotation_deg, np.degrees(np.sqrt(var)), rtol=1e-10)
    np.testing.assert_allclose(bound.scale_percent, 100 * np.sqrt(var), rtol=1e-10)
    np.testing.assert_allclose(bound.translation_A, 1 / np.sqrt(n * f), rtol=1e-10)
    along = 1 / np.sqrt(f * np.sum(s**2, axis=0))  # (y, x): M[0, :] scales s_y, M[1, :] s_x
    np.testing.assert_allclose(bound.matrix_std, np.repeat(along[:, None], 2, axis=1),
                               rtol=1e-10)
    np.testing.assert_allclose(rms_position_bound_A(fisher), np.sqrt(2 / f), rtol=1e-12)
    # Each position counted m times (any information, not only uniform): the covariance ∝ 1/N.
    rng = np.random.default_rng(8)
    a = rng.normal(size=(n, 2, 2))
    varied = a @ a.transpose(0, 2, 1) * 100 + 10 * np.eye(2)
    single = affine_bound(varied, nominal)
    tripled = affine_bound(np.concatenate([varied] * 3), np.concatenate([nominal] * 3))
    np.testing.assert_allclose(tripled.covariance, single.covariance / 3, rtol=1e-9)
    np.testing.assert_allclose(tripled.rotation_deg, single.rotation_deg / np.sqrt(3),
                               rtol=1e-9)
    info = affine_fisher(varied, nominal)
    np.testing.assert_allclose(info, info.T, rtol=1e-12)


def test_affine_bound_about_a_matrix_is_that_of_the_transformed_raster():
    """Linearising about M0 = (1 + σ) R is the same as a raster that is M0 already (the
    rotation and relative scale bounds do not depend on M0's rotation)."""
    f = 250.0
    nominal = raster_positions((7, 7), 0.3)
    fisher = np.broadcast_to(f * np.eye(2), (nominal.shape[0], 2, 2)).copy()
    theta = np.radians(20.0)
    m0 = 1.1 * np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
    plain = affine_bound(fisher, nominal @ m0)
    about = affine_bound(fisher, nominal, matrix=m0)
    np.testing.assert_allclose(about.rotation_deg, plain.rotation_deg, rtol=1e-9)
    np.testing.assert_allclose(about.scale_percent, plain.scale_percent, rtol=1e-9)


def test_ml_estimate_of_one_position_reaches_the_bound():
    """400 Poisson draws at 10⁴ electrons; Fisher scoring from the truth gives the ML estimate
    of (y, x); its variance matches diag(F⁻¹) within sampling error (±8 % std per axis)."""
    obj, probe, origin, dx = _setup(defocus_A=0.0)
    truth = np.array([[0.37, -0.21]])
    scale = dose_scale(probe, 1e4)
    kw = dict(dose_scale=scale)
    fisher = position_fisher(obj, probe, truth, origin, dx, **kw)[0]
    crb = np.diag(np.linalg.inv(fisher))
    mean = expected_counts(obj, probe, truth, origin, dx, **kw)[0]
    rng = np.random.default_rng(2024)
    draws = 400
    counts = rng.poisson(np.broadcast_to(mean, (draws, *mean.shape))).astype(np.float64)
    estimate = np.repeat(truth, draws, axis=0)
    for _ in range(6):
        lam, slopes = counts_and_derivatives(obj, probe, estimate, origin, dx, **kw)
        score = np.einsum("napq,npq->na", slopes, counts / np.maximum(lam, 1e-300) - 1.0)
        info = position_fisher(obj, probe, estimate, origin, dx, **kw)
        estimate = estimate + np.linalg.solve(info, score[:, :, None])[:, :, 0]
    error = estimate - truth
    ratio = error.var(axis=0, ddof=1) / crb
    assert np.all((ratio > 0.78) & (ratio < 1.25)), ratio
    assert np.all(np.isfinite(estimate))
    assert np.all(np.abs(error.mean(axis=0)) < 4 * np.sqrt(crb / draws))


def test_scan_bound_and_errors():
    obj, probe, origin, dx = _setup()
    nominal = raster_positions((3, 3), 0.3)
    _readonly(obj, probe, nominal)
    bound = scan_bound(obj, probe, nominal, nominal, origin, dx, dose_scale=1e4)
    assert bound.crb_A2.shape == (9, 2)
    assert bound.fisher.shape == (9, 2, 2)
    np.testing.assert_allclose(bound.rms_A, rms_position_bound_A(bound.fisher))
    assert np.isfinite(bound.affine.rotation_deg)
    assert bound.affine.scale_percent > 0
    with pytest.raises(ValueError, match="leaves the"):
        position_fisher(obj, probe, np.array([[50.0, 0.0]]), origin, dx)
    with pytest.raises(ValueError, match="detector_px"):
        expected_counts(obj, probe, nominal, origin, dx, detector_px=2 * DETECTOR_PX)
    with pytest.raises(ValueError, match="dose_scale"):
        position_fisher(obj, probe, nominal, origin, dx, dose_scale=-1.0)
