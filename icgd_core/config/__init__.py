"""The reconstruction config: the single source of truth for every run (DESIGN.md §5).

Strict pydantic models (frozen, ``extra="forbid"``, no NaN/Inf), each field documented with its
unit and bounds. Cross-field rules are checked here; rules that also need the data's detector
shape are checked by :func:`check_geometry`.

One module per section (`experiment`, `data`, `engine`, `positions`, `reconstruction`) and
`geometry` for the rules that need the data; every public name is importable from here.
"""

from icgd_core.config._base import ConfigError
from icgd_core.config.data import AxisOrder, DataConfig, DataFormat, DetectorTransform
from icgd_core.config.engine import (
    PROBE_ELECTRONS,
    UPSAMPLE_AUTO_MAX,
    UPSAMPLE_AUTO_THRESHOLD,
    Device,
    EngineConfig,
    NoiseModel,
    Precision,
    UpdateMode,
    Upsample,
)
from icgd_core.config.experiment import AberrationsConfig, ExperimentConfig
from icgd_core.config.geometry import Geometry, check_geometry
from icgd_core.config.positions import (
    AffineConfig,
    HPFConfig,
    LineConfig,
    LowFrequencySource,
    LPFConfig,
    PositionsConfig,
    ProbeDuringAffine,
    ScheduleConfig,
    Stage2Remainder,
    StepDenominator,
    Stopping,
)
from icgd_core.config.reconstruction import (
    AnalysisConfig,
    CalibrationConfig,
    CalibrationMethod,
    Mode,
    ReconstructionConfig,
    example_config,
)

__all__ = [
    "PROBE_ELECTRONS",
    "UPSAMPLE_AUTO_MAX",
    "UPSAMPLE_AUTO_THRESHOLD",
    "AberrationsConfig",
    "AffineConfig",
    "AnalysisConfig",
    "AxisOrder",
    "CalibrationConfig",
    "CalibrationMethod",
    "ConfigError",
    "DataConfig",
    "DataFormat",
    "DetectorTransform",
    "Device",
    "EngineConfig",
    "ExperimentConfig",
    "Geometry",
    "HPFConfig",
    "LPFConfig",
    "LineConfig",
    "LowFrequencySource",
    "Mode",
    "NoiseModel",
    "PositionsConfig",
    "Precision",
    "ProbeDuringAffine",
    "ReconstructionConfig",
    "ScheduleConfig",
    "Stage2Remainder",
    "StepDenominator",
    "Stopping",
    "UpdateMode",
    "Upsample",
    "check_geometry",
    "example_config",
]
