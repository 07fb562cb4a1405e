"""Forward simulation of a 4D-STEM dataset with known scan-position errors.

The route is deliberately independent of the reconstruction engine: the exit wave of each
position is the centred probe times the object evaluated *analytically* at the window's sample
points around the true position (no gridded object, no sub-pixel probe shift), so tests that
compare the engine with these patterns compare two different discretisations.

Frame: the nominal raster is centred on the scan centre, the origin ``(0, 0)`` Å
(:func:`icgd_core.io.positions.raster_positions`), a Mo column sits at the origin unless the
crystal says otherwise, and the error fields act about the scan centre.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from icgd_core._arrays import readonly
from icgd_core.config import (
    DataConfig,
    ExperimentConfig,
    ReconstructionConfig,
    check_geometry,
)
from icgd_core.conventions import COMPLEX, POSITION, REAL
from icgd_core.fft import fft2, fftshift
from icgd_core.io.positions import raster_positions
from icgd_core.physics import (
    Aberrations,
    detector_pixel_invA,
    make_probe,
    real_space_pixel_A,
)
from icgd_core.simulate.errors import ErrorCase, ScanErrorParams, ScanErrors, scan_errors
from icgd_core.simulate.lattice import CrystalParams, transmission

__all__ = ["Simulation", "SimulationParams", "diffraction_patterns", "simulate"]

_SCAN_CENTRE_A = (0.0, 0.0)
_OBJECT_PAD_PX = 2


@dataclass(frozen=True)
class SimulationParams:
    """Experiment, scan, dose, specimen and error magnitudes of a simulation."""

    energy_eV: float = 80e3
    """Beam energy, eV."""
    semiangle_mrad: float = 30.0
    """Probe-forming semi-angle, mrad."""
    defocus_A: float = 0.0
    """Defocus, Å (C10 = −defocus_A, the config's convention)."""
    detector_px: int = 64
    """Detector (= probe window) side K, pixels."""
    detector_pixel_mrad: float = 1.8975
    """Angular size of one detector pixel, mrad."""
    scan_shape: tuple[int, int] = (32, 32)
    """``(Ny, Nx)`` scan points; x (axis 1) is the fast axis."""
    scan_step_A: float = 0.3
    """Nominal scan step, Å."""
    oversample: int = 1
    """Exit waves sampled this many times finer than the reconstruction pixel; the detector
    keeps the central ``detector_px`` pixels of the wider pattern, so what scatters beyond its
    edge is lost, as on a real detector (1: the window is the detector, nothing is lost)."""
    dose_e_per_A2: float | None = None
    """Dose, e/Å² (electrons per position = dose × step²) with Poisson noise; none = noise-free
    intensities that sum to 1 per position (fractions of the incident probe)."""
    crystal: CrystalParams = field(default_factory=CrystalParams)
    """The specimen (1H-MoS2-like phase object, 3.16 Å lattice constant)."""
    errors: ScanErrorParams = field(default_factory=ScanErrorParams)
    """Magnitudes of the scan-position errors."""

    def __post_init__(self) -> None:
        ny, nx = self.scan_shape
        if ny < 1 or nx < 1:
            raise ValueError(f"scan_shape must be positive, got {self.scan_shape}")
        if self.detector_px < 8:
            raise ValueError(f"detector_px must be ≥ 8, got {self.detector_px}")
        if not (isinstance(self.oversample, int) and 1 <= self.oversample <= 8):
            raise ValueError(f"oversample must be a whole number in [1, 8], got {self.oversample}")
        if not self.scan_step_A > 0:
            raise ValueError(f"scan_step_A must be > 0, got {self.scan_step_A}")
        if self.dose_e_per_A2 is not None and not self.dose_e_per_A2 > 0:
            raise ValueError(f"dose_e_per_A2 must be > 0 or None, got {self.dose_e_per_A2}")

    @property
    def electrons_per_position(self) -> float | None:
        """Dose × step², or none for noise-free data."""
        if self.dose_e_per_A2 is None:
            return None
        return self.dose_e_per_A2 * self.scan_step_A**2

    @property
    def pixel_invA(self) -> float:
        """Detector pixel, 1/Å."""
        return detector_pixel_invA(self.energy_eV, pixel_mrad=self.detector_pixel_mrad)

    @property
    def pixel_size_A(self) -> float:
        """Real-space pixel of the probe window and the object grid, Å."""
        return real_space_pixel_A(self.detector_px, self.pixel_invA)

    def experiment(self) -> ExperimentConfig:
        """The experiment section of a reconstruction config for these data."""
        return ExperimentConfig(
            energy_eV=self.energy_eV,
            semiangle_mrad=self.semiangle_mrad,
            defocus_A=self.defocus_A,
            detector_pixel_mrad=self.detector_pixel_mrad,
            scan_step_A=self.scan_step_A,
        )


@dataclass(frozen=True)
class Simulation:
    """A simulated dataset and its ground truth. Arrays are read-only."""

    case: ErrorCase
    params: SimulationParams
    patterns: np.ndarray
    """float32 ``(Ny, Nx, K, K)``, detector layout (zero frequency at ``(K//2, K//2)``)."""
    positions_nominal_A: np.ndarray
    """float64 ``(N, 2)`` ``(y, x)`` Å: the raster, centred on the scan centre (the origin)."""
    positions_true_A: np.ndarray
    """float64 ``(N, 2)``: where the probe really was."""
    errors: ScanErrors
    """The error field split by class."""
    object_true: np.ndarray
    """complex64 ``(My, Mx)``: the object on the reconstruction grid."""
    object_origin_A: tuple[float, float]
    """Position ``(y, x)`` Å of object pixel ``(0, 0)``."""
    pixel_size_A: float
    """Object and probe-window pixel, Å."""
    probe_true: np.ndarray
    """complex64 ``(K, K)`` centred at ``(K//2, K//2)``; ``Σ|P|²`` = electrons per position
    (1 for noise-free data)."""
    scan_centre_A: tuple[float, float] = field(default=_SCAN_CENTRE_A)

    @property
    def scan_shape(self) -> tuple[int, int]:
        """``(Ny, Nx)``."""
        return self.params.scan_shape

    @property
    def scan_step_A(self) -> float:
        """Nominal step, Å."""
        return self.params.scan_step_A

    def to_config(self) -> ReconstructionConfig:
        """A reconstruction config (every other section at its default) for these data."""
        return ReconstructionConfig(experiment=self.params.experiment(), data=DataConfig())


def diffraction_patterns(
    positions_A: np.ndarray,
    probe: np.ndarray,
    pixel_size_A: float,
    crystal: CrystalParams,
    *,
    chunk: int = 64,
) -> np.ndarray:
    """Noise-free patterns ``(N, K, K)`` float32 in the detector layout (fftshifted).

    ``|F[P · exp(i φ(r_n + s))]|²`` with ``F`` the orthonormal FFT, ``P`` the centred probe and
    ``s`` the window's sample offsets ``(j − K//2) · pixel_size_A`` per axis.
    """
    k = probe.shape[-1]
    offsets = (np.arange(k) - k // 2) * pixel_size_A
    grid = np.stack(np.meshgrid(offsets, offsets, indexing="ij"), axis=-1)  # (K, K, 2)
    out = np.empty((positions_A.shape[0], k, k), dtype=REAL)
    for start in range(0, positions_A.shape[0], chunk):
        r = positions_A[start : start + chunk]
        points = r[:, None, None, :] + grid[None]
        exit_wave = probe[None].astype(np.complex128) * transmission(points, crystal)
        intensity = np.abs(fft2(exit_wave)) ** 2
        out[start : start + chunk] = fftshift(intensity)
    return out


def _object_grid(
    positions_A: np.ndarray, window_px: int, pixel_size_A: float
) -> tuple[tuple[float, float], tuple[int, int]]:
    """Origin and shape of a grid holding every probe window of ``positions_A`` with a margin."""
    lo = positions_A.min(axis=0)
    hi = positions_A.max(axis=0)
    origin = lo - (window_px // 2 + _OBJECT_PAD_PX) * pixel_size_A
    span = np.ceil((hi - lo) / pixel_size_A).astype(int)
    shape = span + window_px + 2 * _OBJECT_PAD_PX + 1
    return (float(origin[0]), float(origin[1])), (int(shape[0]), int(shape[1]))


def simulate(case: ErrorCase, params: SimulationParams, rng: np.random.Generator) -> Simulation:
    """Simulate a dataset of ``case`` with ``params``; every random draw comes from ``rng``."""
    case = ErrorCase(case)
    experiment = params.experiment()
    check_geometry(ReconstructionConfig(experiment=experiment), (params.detector_px,) * 2)
    rng_errors, rng_noise = rng.spawn(2)
    k = params.detector_px
    dx = params.pixel_size_A
    k_wide = k * params.oversample
    nominal = raster_positions(params.scan_shape, params.scan_step_A, centre_A=_SCAN_CENTRE_A)
    errors = scan_errors(
        case, nominal, params.scan_shape, _SCAN_CENTRE_A, params.errors, rng_errors
    )
    true = errors.apply(nominal)

    electrons = params.electrons_per_position
    total = 1.0 if electrons is None else electrons
    probe_unit, probe_wide = (
        make_probe(
            side,
            params.energy_eV,
            params.semiangle_mrad,
            params.pixel_invA,
            Aberrations(C10_A=-params.defocus_A),
            total_intensity=1.0,
        )
        for side in (k, k_wide)
    )
    intensity = diffraction_patterns(true, probe_wide, dx / params.oversample, params.crystal)
    if k_wide != k:  # the detector: the central K × K of the wider pattern (zero at K_wide//2)
        first = k_wide // 2 - k // 2
        intensity = np.ascontiguousarray(intensity[:, first : first + k, first : first + k])
    if electrons is not None:
        intensity = rng_noise.poisson(intensity.astype(np.float64) * electrons).astype(REAL)

    origin, shape = _object_grid(np.concatenate([nominal, true]), k, dx)
    iy, ix = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    pixels = np.stack([iy, ix], axis=-1) * dx + np.asarray(origin)
    obj = transmission(pixels, params.crystal).astype(COMPLEX)

    ny, nx = params.scan_shape
    return Simulation(
        case=case,
        params=params,
        patterns=readonly(intensity.reshape(ny, nx, k, k)),
        positions_nominal_A=readonly(nominal.astype(POSITION)),
        positions_true_A=readonly(true.astype(POSITION)),
        errors=errors,
        object_true=readonly(obj),
        object_origin_A=origin,
        pixel_size_A=dx,
        probe_true=readonly((probe_unit * np.float32(math.sqrt(total))).astype(COMPLEX)),
    )
