"""The whole config (`ReconstructionConfig`), its calibration and analysis sections."""

from enum import StrEnum
from typing import Annotated, Self

from pydantic import Field, model_validator

from icgd_core.config._base import _Strict
from icgd_core.config.data import DataConfig
from icgd_core.config.engine import EngineConfig
from icgd_core.config.experiment import ExperimentConfig
from icgd_core.config.positions import (
    AffineConfig,
    HPFConfig,
    LineConfig,
    LPFConfig,
    PositionsConfig,
    ScheduleConfig,
)

__all__ = [
    "AnalysisConfig",
    "CalibrationConfig",
    "CalibrationMethod",
    "Mode",
    "ReconstructionConfig",
    "example_config",
]


class Mode(StrEnum):
    """Which position-correction protocol runs."""

    ICGD = "icgd"
    GD = "gd"
    NONE = "none"


class CalibrationMethod(StrEnum):
    """Geometric calibration variant (DESIGN.md §4.5)."""

    JACOBIAN = "jacobian"
    FOURIER = "fourier"


class CalibrationConfig(_Strict):
    """Stage 0: non-iterative geometric calibration of the scan affine."""

    enabled: bool = True
    """Estimate the global scan affine from the centre of mass and start from it when it is
    sure (sign, uncertainty, signal); otherwise keep the nominal raster and record why."""
    method: CalibrationMethod = CalibrationMethod.JACOBIAN
    """``jacobian`` (SVD of the CoM Jacobian symmetry) or ``fourier`` (CoM Bragg peaks)."""


_SPECIES = Annotated[str, Field(min_length=1, max_length=16, pattern=r"^[A-Za-z0-9_+-]+$")]


class AnalysisConfig(_Strict):
    """Precision analysis of the final phase (paper Fig. 8): Gaussian fits of the atom
    columns, bond lengths and angles by species pair, displacements from a fitted lattice.
    It runs after a completed job where the phase is atom-resolved and declines with the
    reason otherwise; the defaults are MoS2's."""

    enabled: bool = True
    """Analyse the final phase and store the result with the job (``analysis/…``, report)."""
    species: tuple[_SPECIES, _SPECIES] = ("Mo", "S2")
    """The two column species, brighter first; bonds run from the first to the second."""
    min_separation_A: Annotated[float, Field(gt=0, le=100)] = 1.2
    """Closest two columns may be, Å (MoS2 columns are 1.82 Å apart); (0, 100]."""
    max_bond_A: Annotated[float, Field(gt=0, le=100)] = 2.5
    """Longest bond counted, Å (MoS2: nearest Mo–S2 1.82 Å, next 3.65 Å); (0, 100]."""
    fit_window_A: Annotated[float, Field(gt=0, le=20)] = 1.0
    """Radius of the fit window around each column, Å (≈ 2.5 σ of a MoS2 column); (0, 20]."""
    max_region_A: Annotated[float, Field(ge=6, le=10000)] = 64.0
    """Side of the analysed box at the scan's centre, at most, Å (bounds the worker's time);
    [6, 10000]."""

    @model_validator(mode="after")
    def _distinct(self) -> Self:
        if self.species[0] == self.species[1]:
            raise ValueError(f"analysis.species: give two different labels, got {self.species}")
        return self


class ReconstructionConfig(_Strict):
    """Everything a reconstruction needs besides the data."""

    experiment: ExperimentConfig
    """The microscope and scan."""
    data: DataConfig = DataConfig()
    """Where the patterns are in the input file."""
    calibration: CalibrationConfig = CalibrationConfig()
    """Stage 0 geometric calibration."""
    engine: EngineConfig = EngineConfig()
    """The ePIE engine."""
    positions: PositionsConfig = PositionsConfig()
    """The GD position update."""
    schedule: ScheduleConfig = ScheduleConfig()
    """Stage boundaries."""
    affine: AffineConfig = AffineConfig()
    """Affine constraint."""
    line: LineConfig = LineConfig()
    """Line constraint."""
    lpf: LPFConfig = LPFConfig()
    """LPF constraint."""
    hpf: HPFConfig = HPFConfig()
    """HPF constraint."""
    analysis: AnalysisConfig = AnalysisConfig()
    """Precision analysis of the result."""
    mode: Mode = Mode.ICGD
    """``icgd`` (the protocol), ``gd`` (conventional GD in stages 2–3) or ``none`` (fixed)."""
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0
    """Seed of the run's random generator (batch order)."""

    @classmethod
    def json_schema(cls) -> dict:
        """The JSON Schema of the config, as published by the service."""
        return cls.model_json_schema()


def example_config() -> ReconstructionConfig:
    """A complete config with every field at its default; experiment values are placeholders
    (those of the bundled 80 kV MoS2 simulation) to be edited for a real dataset."""
    return ReconstructionConfig(
        experiment=ExperimentConfig(
            energy_eV=80e3, semiangle_mrad=30.0, detector_pixel_mrad=1.8975, scan_step_A=0.3
        )
    )
