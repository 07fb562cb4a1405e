"""The microscope and the scan: what the user measured (``experiment``)."""

from typing import Annotated, Self

from pydantic import Field, model_validator

from icgd_core.config._base import _Strict
from icgd_core.physics import (
    Aberrations,
    detector_pixel_invA,
    wavelength_A,
)

__all__ = ["AberrationsConfig", "ExperimentConfig"]


_Length = Annotated[float, Field(ge=-1e6, le=1e6)]


class AberrationsConfig(_Strict):
    """Probe aberrations beyond defocus (Krivanek notation), lengths in Å, angles in degrees."""

    C12_A: _Length = 0.0
    """Twofold astigmatism magnitude, Å."""
    C12_angle_deg: Annotated[float, Field(ge=-360, le=360)] = 0.0
    """Twofold astigmatism azimuth, degrees."""
    C21_A: _Length = 0.0
    """Axial coma magnitude, Å."""
    C21_angle_deg: Annotated[float, Field(ge=-360, le=360)] = 0.0
    """Axial coma azimuth, degrees."""
    C23_A: _Length = 0.0
    """Threefold astigmatism magnitude, Å."""
    C23_angle_deg: Annotated[float, Field(ge=-360, le=360)] = 0.0
    """Threefold astigmatism azimuth, degrees."""
    C30_A: Annotated[float, Field(ge=-1e9, le=1e9)] = 0.0
    """Spherical aberration, Å (1 mm = 1e7 Å)."""


class ExperimentConfig(_Strict):
    """The microscope and scan, as set on the instrument."""

    energy_eV: Annotated[float, Field(ge=1e3, le=1e7)]
    """Beam energy in eV (e.g. 80000 for 80 kV); 1 keV to 10 MeV."""
    semiangle_mrad: Annotated[float, Field(gt=0, le=300)]
    """Probe-forming aperture semi-angle in mrad; (0, 300]."""
    defocus_A: _Length = 0.0
    """Defocus in Å, as abTEM and the shared data define it: C10 = −defocus_A."""
    aberrations: AberrationsConfig = AberrationsConfig()
    """Higher-order aberrations; all zero by default."""
    detector_pixel_mrad: Annotated[float, Field(gt=0, le=100)] | None = None
    """Angular size of one detector pixel in mrad; give this or ``detector_pixel_invA``."""
    detector_pixel_invA: Annotated[float, Field(gt=0, le=100)] | None = None
    """Size of one detector pixel in 1/Å; give this or ``detector_pixel_mrad``."""
    scan_step_A: Annotated[float, Field(gt=0, le=1e4)]
    """Nominal scan step in Å (same along both scan axes)."""
    scan_rotation_deg: Annotated[float, Field(ge=-360, le=360)] = 0.0
    """Nominal rotation of the scan axes relative to the detector axes, degrees."""

    @model_validator(mode="after")
    def _one_detector_sampling(self) -> Self:
        if (self.detector_pixel_mrad is None) == (self.detector_pixel_invA is None):
            raise ValueError(
                "experiment: give exactly one of detector_pixel_mrad or detector_pixel_invA"
            )
        return self

    @property
    def wavelength_A(self) -> float:
        """Relativistic electron wavelength, Å."""
        return wavelength_A(self.energy_eV)

    @property
    def pixel_invA(self) -> float:
        """Detector pixel in 1/Å."""
        return detector_pixel_invA(
            self.energy_eV, pixel_mrad=self.detector_pixel_mrad, pixel_invA=self.detector_pixel_invA
        )

    def aberrations_full(self) -> Aberrations:
        """All aberrations including C10 = −defocus."""
        a = self.aberrations
        return Aberrations(
            C10_A=-self.defocus_A,
            C12_A=a.C12_A,
            C12_angle_deg=a.C12_angle_deg,
            C21_A=a.C21_A,
            C21_angle_deg=a.C21_angle_deg,
            C23_A=a.C23_A,
            C23_angle_deg=a.C23_angle_deg,
            C30_A=a.C30_A,
        )
