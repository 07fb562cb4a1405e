"""Oracle tests of the FFT conventions and the electron-optical physics."""

import numpy as np
import pytest

from icgd_core.fft import fft2, fftfreq_grid, ifft2
from icgd_core.physics import (
    Aberrations,
    aperture_radius_px,
    detector_pixel_invA,
    fourier_shift,
    make_probe,
    real_space_pixel_A,
    shift_ramps,
    wavelength_A,
)


def _gaussian(shape, centre, sigma):
    y = np.arange(shape[0])[:, None]
    x = np.arange(shape[1])[None, :]
    return np.exp(-((y - centre[0]) ** 2 + (x - centre[1]) ** 2) / (2 * sigma**2))


def test_fft_is_orthonormal_parseval_and_inverse():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 40, 56)) + 1j * rng.normal(size=(3, 40, 56))
    spectrum = fft2(a)
    np.testing.assert_allclose(
        np.sum(np.abs(spectrum) ** 2, axis=(1, 2)), np.sum(np.abs(a) ** 2, axis=(1, 2)), rtol=1e-12
    )
    np.testing.assert_allclose(ifft2(spectrum), a, atol=1e-12)
    # zero frequency at index 0: the DC term is the sum / sqrt(K_y K_x)
    np.testing.assert_allclose(spectrum[:, 0, 0], a.sum(axis=(1, 2)) / np.sqrt(40 * 56))


def test_fft_out_argument_fills_the_buffer():
    a = np.random.default_rng(2).normal(size=(16, 16)).astype(np.complex64)
    out = np.empty_like(a)
    result = fft2(a, out=out)
    assert result is out
    np.testing.assert_allclose(out, fft2(a), rtol=1e-6)


def test_fftfreq_grid_spacing():
    ky, kx = fftfreq_grid((8, 10), spacing=0.5)
    assert ky.shape == (8, 1)
    assert kx.shape == (1, 10)
    assert ky[1, 0] == pytest.approx(1 / (8 * 0.5))
    assert kx[0, 1] == pytest.approx(1 / (10 * 0.5))


@pytest.mark.parametrize("shift", [(2.3, -1.7), (-0.5, 0.25), (7.0, 3.0)])
def test_fourier_shift_matches_the_analytic_shifted_gaussian(shift):
    # σ = 3 px: the spectrum at Nyquist is exp(-2π²σ²/4) ≈ 1e-19, the tails at the edge ≈ 1e-15,
    # so the periodic Fourier shift is exact to round-off.
    shape, centre, sigma = (64, 64), (30.0, 33.0), 3.0
    g = _gaussian(shape, centre, sigma)
    expected = _gaussian(shape, (centre[0] + shift[0], centre[1] + shift[1]), sigma)
    np.testing.assert_allclose(fourier_shift(g, shift), expected, atol=1e-12)
    np.testing.assert_allclose(fourier_shift(g.astype(np.complex128), shift), expected, atol=1e-12)


def test_shift_ramps_move_content_by_plus_shift():
    k = 48
    shifts = np.array([[1.25, -2.5], [0.0, 0.0], [-3.75, 0.5]])
    g = _gaussian((k, k), (20.0, 25.0), 2.5)
    ramps = shift_ramps(shifts, k)
    assert ramps.shape == (3, k, k)
    assert ramps.dtype == np.complex64
    moved = ifft2(fft2(g)[None] * ramps).real
    for m, s in zip(moved, shifts, strict=True):
        expected = _gaussian((k, k), (20.0 + s[0], 25.0 + s[1]), 2.5)
        np.testing.assert_allclose(m, expected, atol=2e-6)  # complex64 ramps: ~1e-7 relative


@pytest.mark.parametrize(
    ("energy_eV", "tabulated_A"), [(80e3, 0.041757), (200e3, 0.025079), (300e3, 0.019687)]
)
def test_relativistic_wavelength_matches_tables(energy_eV, tabulated_A):
    # tables give 5 significant digits
    assert wavelength_A(energy_eV) == pytest.approx(tabulated_A, abs=6e-7)


def test_detector_sampling_and_real_space_pixel():
    # The shared multislice data: 80 kV, 1.897512 mrad = 0.0454416 1/Å, pixel 0.343848 Å.
    inv_a = detector_pixel_invA(80e3, pixel_mrad=1.897512071906628)
    assert inv_a == pytest.approx(0.04544159723, rel=1e-8)
    assert detector_pixel_invA(80e3, pixel_invA=0.05) == 0.05
    assert real_space_pixel_A(64, inv_a) == pytest.approx(0.34384794884, rel=1e-8)
    with pytest.raises(ValueError, match="exactly one"):
        detector_pixel_invA(80e3)


@pytest.mark.parametrize(("semiangle", "pixel_mrad"), [(30.0, 1.8975), (21.4, 0.9)])
def test_aperture_radius_in_pixels_is_semiangle_over_detector_pixel(semiangle, pixel_mrad):
    inv_a = detector_pixel_invA(80e3, pixel_mrad=pixel_mrad)
    assert aperture_radius_px(80e3, semiangle, inv_a) == pytest.approx(semiangle / pixel_mrad)


def test_probe_aperture_has_the_expected_radius_and_area():
    k, semiangle, pixel_mrad = 64, 30.0, 1.8975
    inv_a = detector_pixel_invA(80e3, pixel_mrad=pixel_mrad)
    probe = make_probe(k, 80e3, semiangle, inv_a, Aberrations(), total_intensity=5.0)
    assert probe.dtype == np.complex64
    assert probe.shape == (k, k)
    assert np.sum(np.abs(probe) ** 2) == pytest.approx(5.0, rel=1e-5)
    # in focus the probe is real and peaks at the window centre
    assert np.unravel_index(np.argmax(np.abs(probe)), probe.shape) == (k // 2, k // 2)
    amplitude = np.abs(np.fft.fftshift(fft2(np.fft.ifftshift(probe))))
    amplitude /= amplitude.max()
    r = semiangle / pixel_mrad
    yy, xx = np.mgrid[:k, :k] - k // 2
    dist = np.hypot(yy, xx)
    assert np.all(amplitude[dist < r - 0.5] > 0.999)
    assert np.all(amplitude[dist > r + 0.5] < 1e-3)
    # the anti-aliased edge keeps the disc's area to the lattice-counting error (~r^(2/3) px)
    assert amplitude.sum() == pytest.approx(np.pi * r**2, abs=2 * r ** (2 / 3))


def test_defocused_probe_spreads_to_the_geometric_disc():
    # Geometric optics: defocus Δf spreads the probe over a disc of radius Δf·α whose RMS radius
    # is Δf·α/√2; diffraction (λ/α = 1.4 Å here) is a ~10 % correction at Δf·α = 15 Å.
    k, pixel_mrad, semiangle, defocus = 128, 0.9, 30.0, 500.0
    inv_a = detector_pixel_invA(80e3, pixel_mrad=pixel_mrad)
    dx = real_space_pixel_A(k, inv_a)
    probe = make_probe(k, 80e3, semiangle, inv_a, Aberrations(C10_A=-defocus))
    intensity = np.abs(probe) ** 2
    yy, xx = (np.mgrid[:k, :k] - k // 2) * dx
    rms = np.sqrt(np.sum(intensity * (yy**2 + xx**2)) / intensity.sum())
    assert rms == pytest.approx(defocus * semiangle * 1e-3 / np.sqrt(2), rel=0.1)
    # ±defocus are mirror images in intensity (χ → −χ conjugates a symmetric aperture)
    opposite = make_probe(k, 80e3, semiangle, inv_a, Aberrations(C10_A=defocus))
    np.testing.assert_allclose(
        np.sum(np.abs(opposite) ** 2 * (yy**2 + xx**2)) / np.sum(np.abs(opposite) ** 2),
        rms**2,
        rtol=1e-4,
    )
