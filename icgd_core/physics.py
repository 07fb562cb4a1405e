"""Electron-optical physics: wavelength, sampling, the probe, sub-pixel shifts.

Lengths in Å, angles in mrad (rad inside formulas), energies in eV. Arrays follow
:mod:`icgd_core.conventions`.
"""

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from icgd_core.fft import fft2, fftfreq, fftfreq_grid, fftshift, ifft2

__all__ = [
    "Aberrations",
    "aperture_radius_px",
    "depth_of_field_A",
    "detector_pixel_invA",
    "fourier_shift",
    "make_probe",
    "real_space_pixel_A",
    "shift_ramps",
    "wavelength_A",
]

_H = 6.62607015e-34  # Planck constant, J s
_M0 = 9.1093837015e-31  # electron rest mass, kg
_E = 1.602176634e-19  # elementary charge, C
_C = 299792458.0  # speed of light, m/s


def wavelength_A(energy_eV: float) -> float:
    """Relativistic electron wavelength in Å at the accelerating energy ``energy_eV``."""
    energy_J = energy_eV * _E
    momentum = np.sqrt(2.0 * _M0 * energy_J * (1.0 + energy_J / (2.0 * _M0 * _C**2)))
    return float(_H / momentum * 1e10)


def depth_of_field_A(energy_eV: float, semiangle_mrad: float) -> float:
    """The probe's depth of field ``λ / α²`` in Å: beyond this defocus the probe spans several
    atomic columns and the patterns carry the specimen as a shadow image in the bright-field
    disc (a Ronchigram) rather than as dark-field scattering of one column."""
    return wavelength_A(energy_eV) / (semiangle_mrad * 1e-3) ** 2


def detector_pixel_invA(
    energy_eV: float, *, pixel_mrad: float | None = None, pixel_invA: float | None = None
) -> float:
    """Detector pixel in 1/Å, from its angular size in mrad or given directly."""
    if pixel_invA is not None and pixel_mrad is None:
        return float(pixel_invA)
    if pixel_mrad is not None and pixel_invA is None:
        return float(pixel_mrad) * 1e-3 / wavelength_A(energy_eV)
    raise ValueError("give exactly one of pixel_mrad or pixel_invA")


def real_space_pixel_A(window_px: int, pixel_invA: float) -> float:
    """Reconstruction pixel ``dx = 1 / (K Δk)`` in Å for a ``K``-pixel window."""
    return 1.0 / (window_px * pixel_invA)


def aperture_radius_px(energy_eV: float, semiangle_mrad: float, pixel_invA: float) -> float:
    """Radius of the bright-field disc on the detector, in detector pixels."""
    return semiangle_mrad * 1e-3 / wavelength_A(energy_eV) / pixel_invA


@dataclass(frozen=True)
class Aberrations:
    """Axial aberration coefficients in Å (Krivanek notation), angles in degrees.

    ``C10`` is −defocus (``C10 = -defocus_A``), the convention of abTEM and of the shared data.
    """

    C10_A: float = 0.0
    C12_A: float = 0.0
    C12_angle_deg: float = 0.0
    C21_A: float = 0.0
    C21_angle_deg: float = 0.0
    C23_A: float = 0.0
    C23_angle_deg: float = 0.0
    C30_A: float = 0.0


def _aberration_phase(
    theta: npt.NDArray[np.float64], phi: npt.NDArray[np.float64], lam_A: float, ab: Aberrations
) -> npt.NDArray[np.float64]:
    """Aberration function χ(θ, φ) in rad (θ in rad)."""
    chi = (
        0.5 * theta**2 * (ab.C10_A + ab.C12_A * np.cos(2 * (phi - np.deg2rad(ab.C12_angle_deg))))
        + theta**3 / 3.0 * ab.C21_A * np.cos(phi - np.deg2rad(ab.C21_angle_deg))
        + theta**3 / 3.0 * ab.C23_A * np.cos(3 * (phi - np.deg2rad(ab.C23_angle_deg)))
        + 0.25 * theta**4 * ab.C30_A
    )
    phase: npt.NDArray[np.float64] = 2.0 * np.pi / lam_A * chi
    return phase


def make_probe(
    window_px: int,
    energy_eV: float,
    semiangle_mrad: float,
    pixel_invA: float,
    aberrations: Aberrations,
    *,
    total_intensity: float = 1.0,
) -> npt.NDArray[np.complex64]:
    """The probe in real space, complex64 ``(K, K)``, centred at pixel ``(K//2, K//2)``.

    A circular aperture of ``semiangle_mrad`` (edge anti-aliased over one detector pixel) times
    ``exp(-i χ)``; scaled so that ``Σ|P|² = total_intensity`` (the mean measured pattern sum).
    """
    lam = wavelength_A(energy_eV)
    dx = real_space_pixel_A(window_px, pixel_invA)
    ky, kx = fftfreq_grid((window_px, window_px), dx)
    k = np.sqrt(ky**2 + kx**2)
    theta = k * lam
    phi = np.arctan2(ky, kx)
    radius_px = aperture_radius_px(energy_eV, semiangle_mrad, pixel_invA)
    aperture = np.clip(radius_px - k / pixel_invA + 0.5, 0.0, 1.0)
    spectrum = aperture * np.exp(-1j * _aberration_phase(theta, phi, lam, aberrations))
    probe = fftshift(ifft2(spectrum))
    probe *= np.sqrt(total_intensity / np.sum(np.abs(probe) ** 2))
    return probe.astype(np.complex64)


def shift_ramps(shifts_px: npt.ArrayLike, window_px: int) -> npt.NDArray[np.complex64]:
    """Fourier phase ramps ``(B, K, K)`` complex64 that shift a window by ``shifts_px`` (B, 2).

    Multiplying a window's FFT by the ramp moves its content by ``+shift`` pixels (y, x).
    Built as the outer product of two 1D ramps, so it costs O(B K²) without transcendental
    calls per pixel.
    """
    freq = fftfreq(window_px)
    shifts = np.asarray(shifts_px, dtype=np.float64)
    ramp_y = np.exp(-2j * np.pi * shifts[:, 0, None] * freq[None, :]).astype(np.complex64)
    ramp_x = np.exp(-2j * np.pi * shifts[:, 1, None] * freq[None, :]).astype(np.complex64)
    ramps: npt.NDArray[np.complex64] = ramp_y[:, :, None] * ramp_x[:, None, :]
    return ramps


def fourier_shift(a: np.ndarray, shift_px: tuple[float, float]) -> np.ndarray:
    """Periodic sub-pixel shift of a 2D array by ``shift_px`` (y, x) pixels, content moves +."""
    ky, kx = fftfreq_grid(a.shape[-2:])
    ramp = np.exp(-2j * np.pi * (ky * shift_px[0] + kx * shift_px[1]))
    shifted = ifft2(fft2(a) * ramp)
    if np.isrealobj(a):
        return shifted.real.astype(a.dtype)
    return shifted.astype(a.dtype)
