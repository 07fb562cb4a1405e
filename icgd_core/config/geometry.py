"""Rules that need the data's detector (and scan) shape: the derived sampling."""

from icgd_core.config._base import ConfigError, _Strict
from icgd_core.config.engine import Upsample
from icgd_core.config.reconstruction import ReconstructionConfig
from icgd_core.physics import (
    aperture_radius_px,
    real_space_pixel_A,
)

__all__ = ["Geometry", "check_geometry"]


class Geometry(_Strict):
    """Derived sampling of a config applied to a detector of ``detector_px`` pixels.

    ``window_px`` (probe window and model diffraction window) is ``engine.upsample ×
    detector_px`` (for ``auto``, which the data decide, the detector's own grid); ``pixel_size_A``
    is the object pixel, ``1 / (window_px Δk)``.
    """

    window_px: int
    detector_px: int
    pixel_size_A: float
    aperture_radius_px: float
    probe_radius_A: float

    @property
    def upsample(self) -> int:
        """``window_px / detector_px``: how many times finer the object grid is than the
        detector defines."""
        return self.window_px // self.detector_px


def check_geometry(
    config: ReconstructionConfig,
    detector_shape: tuple[int, int],
    scan_shape: tuple[int, int] | None = None,
) -> Geometry:
    """Check that the config can work with a ``detector_shape`` detector (after crop/bin) and,
    given ``scan_shape`` (a reconstruction of that scan, not a simulation), with the scan.

    Raises :class:`ConfigError` naming the field and the fix when the bright-field disc does not
    fit the detector, is too small to sample, or the probe does not fit its window; with a
    scan of more than one position, also when the scan step is not smaller than the probe's
    diameter (no overlap between neighbouring positions: nothing ties their object patches
    together, the reconstruction is undetermined and diverges).
    """
    ky, kx = detector_shape
    if ky != kx:
        raise ConfigError(
            f"data.detector_crop_px: the detector window is {ky}×{kx}; a square window is "
            "needed (set data.detector_crop_px)",
            field="data.detector_crop_px",
        )
    exp = config.experiment
    pixel_invA = exp.pixel_invA * config.data.detector_bin
    radius_px = aperture_radius_px(exp.energy_eV, exp.semiangle_mrad, pixel_invA)
    if radius_px >= ky / 2:
        raise ConfigError(
            f"experiment.semiangle_mrad: the bright-field disc (radius {radius_px:.1f} px) does "
            f"not fit the {ky}-pixel detector; check the semi-angle and detector pixel size",
            field="experiment.semiangle_mrad",
        )
    if radius_px < 2:
        sampling = "mrad" if exp.detector_pixel_mrad is not None else "invA"
        raise ConfigError(
            f"experiment.detector_pixel_{sampling}: the bright-field disc is only "
            f"{radius_px:.2f} px "
            "in radius; check the detector pixel size (or reduce data.detector_bin)",
            field=f"experiment.detector_pixel_{sampling}",
        )
    dx = real_space_pixel_A(ky, pixel_invA)
    lam = exp.wavelength_A
    alpha = exp.semiangle_mrad * 1e-3
    defocus_spread = abs(exp.defocus_A) * alpha
    probe_radius = defocus_spread + 2.0 * 0.61 * lam / alpha
    window_A = ky * dx
    if 2 * probe_radius > 0.9 * window_A:
        raise ConfigError(
            f"experiment.defocus_A: the probe (diameter ≈ {2 * probe_radius:.1f} Å) does not fit "
            f"its {window_A:.1f} Å window; reduce the defocus or use a finer detector sampling",
            field="experiment.defocus_A",
        )
    if scan_shape is not None and max(scan_shape) > 1:
        _check_overlap(exp.scan_step_A, probe_radius, window_A)
    # The checks above hold for every factor (the window in Å does not depend on it); ``auto``
    # is reported on the detector's grid until the data choose (the memory check assumes 2).
    upsample = 1 if isinstance(config.engine.upsample, Upsample) else config.engine.upsample
    return Geometry(
        window_px=ky * upsample,
        detector_px=ky,
        pixel_size_A=dx / upsample,
        aperture_radius_px=radius_px,
        probe_radius_A=probe_radius,
    )


def _check_overlap(step_A: float, probe_radius_A: float, window_A: float) -> None:
    """Neighbouring illuminated discs (diameter ``2 probe_radius_A``) ``step_A`` apart overlap
    only when the step is smaller than the diameter."""
    diameter = 2 * probe_radius_A
    if step_A >= diameter:
        raise ConfigError(
            f"experiment.scan_step_A: a scan step of {step_A:g} Å is not smaller than the probe's "
            f"diameter (≈ {diameter:.2f} Å; its window is {window_A:.1f} Å), so neighbouring "
            "positions illuminate disjoint areas, and ptychography needs overlapping "
            f"illumination; check the step and its unit (Å): it must be below {diameter:.2f} Å "
            f"(about {diameter / 2:.2f} Å or less for a well-determined reconstruction), or "
            "the defocus (experiment.defocus_A) that sets the probe's size",
            field="experiment.scan_step_A",
        )
