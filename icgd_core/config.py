"""The reconstruction config: the single source of truth for every run (DESIGN.md §5).

Strict pydantic models (frozen, ``extra="forbid"``, no NaN/Inf), each field documented with its
unit and bounds. Cross-field rules are checked here; rules that also need the data's detector
shape are checked by :func:`check_geometry`.
"""

from enum import StrEnum
from typing import Annotated, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from icgd_core.physics import (
    Aberrations,
    aperture_radius_px,
    detector_pixel_invA,
    real_space_pixel_A,
    wavelength_A,
)

__all__ = [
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
    "ReconstructionConfig",
    "ScheduleConfig",
    "Stage2Remainder",
    "Upsample",
    "check_geometry",
    "example_config",
]


class ConfigError(ValueError):
    """A config that cannot work with the given data; the message names the field and fix.

    ``field`` is the dotted path of the field to change inside a `ReconstructionConfig`
    (``experiment.scan_step_A``), so that a caller can point at it (the service's 422 ``loc``)
    without reading the message; ``None`` when no single field is to blame.
    """

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field

    def __reduce__(self):
        """Pickle with the field (keyword-only, so the default reduction would drop it)."""
        return (type(self), self.args, {"field": self.field})


class _Strict(BaseModel):
    model_config = ConfigDict(
        frozen=True, extra="forbid", allow_inf_nan=False, use_attribute_docstrings=True
    )


class Mode(StrEnum):
    """Which position-correction protocol runs."""

    ICGD = "icgd"
    GD = "gd"
    NONE = "none"


class DataFormat(StrEnum):
    """Input file format; ``auto`` decides from the file's signature and suffix."""

    AUTO = "auto"
    HDF5 = "hdf5"
    NPY = "npy"
    ZARR = "zarr"
    MIB = "mib"


class CalibrationMethod(StrEnum):
    """Geometric calibration variant (DESIGN.md §4.5)."""

    JACOBIAN = "jacobian"
    FOURIER = "fourier"


class Device(StrEnum):
    """Where the engine runs."""

    CPU = "cpu"
    GPU = "gpu"


class Precision(StrEnum):
    """Floating-point precision of the bulk arrays."""

    SINGLE = "complex64"
    DOUBLE = "complex128"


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


class AxisOrder(StrEnum):
    """How the axes of the stored array map to scan points and detector pixels (``data``)."""

    AUTO = "auto"
    """From the file's own metadata (Velox EMD, EMD 1.0 ``dimN`` names, HDF5 dimension
    labels); without metadata, the project's layout unless the shape says otherwise, in which
    case the file is refused (never loaded as wrong patterns)."""
    FRAMES_FIRST = "frames_first"
    """3D ``(frames, det_y, det_x)``: Merlin, .npy stacks, most HDF5 writers."""
    FRAMES_LAST = "frames_last"
    """3D ``(det_y, det_x, frames)``: Velox EMD ``/Data/Image/<id>/Data``."""
    SCAN_SCAN_DET_DET = "scan_scan_det_det"
    """4D ``(scan_y, scan_x, det_y, det_x)``: the project's own layout (DESIGN.md §3)."""
    DET_DET_SCAN_SCAN = "det_det_scan_scan"
    """4D ``(det_y, det_x, scan_y, scan_x)``."""


class DetectorTransform(StrEnum):
    """One of the 8 symmetries of a square detector (the dihedral group D4), applied to each
    recorded frame ``f`` (rows = det_y, columns = det_x) on load, before crop and bin."""

    IDENTITY = "identity"
    """``f``."""
    FLIP_ROWS = "flip_rows"
    """Reverse the order of the rows (upside down): ``f[::-1, :]``, ``np.flipud``."""
    FLIP_COLUMNS = "flip_columns"
    """Reverse the order of the columns (left-right): ``f[:, ::-1]``, ``np.fliplr``."""
    ROTATE_180 = "rotate_180"
    """Both flips: ``f[::-1, ::-1]``, ``np.rot90(f, 2)``."""
    TRANSPOSE = "transpose"
    """Swap det_y and det_x: ``f.T``."""
    ANTITRANSPOSE = "antitranspose"
    """Transpose about the other diagonal: ``f[::-1, ::-1].T``."""
    ROTATE_90 = "rotate_90"
    """A quarter turn counter-clockwise as displayed (row 0 on top): ``np.rot90(f, 1)`` =
    ``f[:, ::-1].T`` (flip_columns, then transpose)."""
    ROTATE_270 = "rotate_270"
    """A quarter turn clockwise as displayed: ``np.rot90(f, -1)`` = ``f[::-1, :].T``
    (flip_rows, then transpose)."""


class DataConfig(_Strict):
    """Where the patterns are in the input file and how to read them."""

    format: DataFormat = DataFormat.AUTO
    """File format; ``auto`` detects HDF5/EMD, .npy, zarr and Merlin .mib."""
    dataset_path: str = Field("datacube", min_length=1, max_length=512)
    """Path of the 4D (or 3D frame-stack) dataset inside an HDF5 file or zarr store."""
    positions_path: str | None = Field(None, min_length=1, max_length=512)
    """Dataset of nominal positions ``(N, 2)`` (y, x) Å inside the file; none = the raster."""
    scan_shape: tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]] | None = None
    """``(Ny, Nx)`` scan shape; needed for 3D frame stacks and .mib files."""
    frame_offset: Annotated[int, Field(ge=0)] = 0
    """Frames to skip at the start of a frame stack (detector trigger offset)."""
    flyback_columns: Annotated[int, Field(ge=0)] = 0
    """Columns at the end of each scan row recorded during fly-back, dropped on load."""
    detector_crop_px: Annotated[int, Field(ge=8)] | None = None
    """Keep a centred ``K × K`` detector window (before binning); none = the whole detector."""
    detector_bin: Annotated[int, Field(ge=1, le=16)] = 1
    """Sum ``b × b`` detector pixels; the detector pixel size in ``experiment`` is unbinned."""
    axis_order: AxisOrder = AxisOrder.AUTO
    """Axis order of the stored array: ``auto`` (from the file's metadata; ambiguous shapes are
    refused), ``frames_first`` / ``frames_last`` (3D), ``scan_scan_det_det`` /
    ``det_det_scan_scan`` (4D)."""
    detector_transform: DetectorTransform = DetectorTransform.IDENTITY
    """Reorient every frame on load, before crop and bin: ``identity``, ``flip_rows``,
    ``flip_columns``, ``rotate_180``, ``transpose``, ``antitranspose``, ``rotate_90``,
    ``rotate_270`` (the 8 elements of D4; see :class:`DetectorTransform`)."""


class CalibrationConfig(_Strict):
    """Stage 0: non-iterative geometric calibration of the scan affine."""

    enabled: bool = True
    """Estimate the global scan affine from the centre of mass and start from it when it is
    sure (sign, uncertainty, signal); otherwise keep the nominal raster and record why."""
    method: CalibrationMethod = CalibrationMethod.JACOBIAN
    """``jacobian`` (SVD of the CoM Jacobian symmetry) or ``fourier`` (CoM Bragg peaks)."""


class NoiseModel(StrEnum):
    """How the modulus constraint weighs the measured intensities."""

    AUTO = "auto"
    """``poisson`` when every intensity is a whole number (counted data), else ``amplitude``."""
    AMPLITUDE = "amplitude"
    """Replace ``|Ψ|`` by ``√I`` (ePIE; Gaussian noise on amplitudes): noise-free or
    high-count data."""
    POISSON = "poisson"
    """Step along the Poisson-likelihood gradient ``Ψ (I − |Ψ|²) / (2|Ψ|² + ε)``: zero mean at
    the truth for counted data, where ``√I`` of sparse dark-field counts is biased."""


class Upsample(StrEnum):
    """``engine.upsample`` chosen from the data (an integer fixes it instead)."""

    AUTO = "auto"
    """1 or 2 by the rule of :attr:`EngineConfig.upsample`."""


UPSAMPLE_AUTO_MAX = 2
"""The largest factor ``engine.upsample = auto`` chooses: what geometry and memory checks assume."""

UPSAMPLE_AUTO_THRESHOLD = 5.0
"""``auto`` upsamples when the counts extrapolated beyond the detector edge are at least this
many times their Poisson noise: the Rose criterion of a detectable signal (see
:attr:`EngineConfig.upsample`)."""


class EngineConfig(_Strict):
    """The ePIE engine."""

    alpha: Annotated[float, Field(gt=0, le=2)] = 1.0
    """ePIE object step size α; (0, 2]."""
    beta: Annotated[float, Field(ge=0, le=2)] = 0.2
    """ePIE probe step size β; 0 keeps the probe fixed; [0, 2] (dense scans want ≤ 0.25)."""
    probe_update_start: Annotated[int, Field(ge=0)] = 1
    """First iteration at which the probe is updated."""
    batch_size: Annotated[int, Field(ge=1, le=65536)] | None = None
    """Largest batch of non-overlapping positions processed at once; none = as large as possible."""
    precision: Precision = Precision.SINGLE
    """Precision of object, probe and wave arrays."""
    noise_model: NoiseModel = NoiseModel.AUTO
    """``amplitude`` (noise-free or high-count data), ``poisson`` (counted, dose-limited data:
    removes the scan expansion that sparse dark-field counts drive through ``amplitude``) or
    ``auto`` (``poisson`` when every intensity is a whole number)."""
    upsample: Upsample | Annotated[int, Field(ge=1, le=4)] = Upsample.AUTO
    """Object grid this many times finer than the detector defines (``1 / (K Δk)``); the model's
    diffraction window grows to ``upsample × K`` and the frequencies beyond the detector are left
    free. ``auto`` (1 or 2, chosen from the data before stage 1, recorded in the results'
    ``upsample`` attribute): sharp atomic potentials scatter beyond the detector edge, which a
    grid of the detector's pitch cannot hold (it biases the positions by 0.05–0.2 Å), while on
    dose-limited data the free frequencies fit noise. The rule: extrapolate the mean pattern's
    outer band beyond the edge (exponential fall-off, fitted per ring) to the counts ``S`` per
    pattern that a 2× window would hold, and upsample when ``S`` is at least
    :data:`UPSAMPLE_AUTO_THRESHOLD` (the Rose criterion) times its Poisson noise ``√S``;
    uncounted data are taken as noise-free and upsampled when ``S`` is at least 10⁻⁴ of the
    pattern. The memory check assumes 2 for ``auto``. An integer fixes it; [1, 4]; costs
    about ``upsample²`` in time."""
    device: Device = Device.CPU
    """``cpu`` (NumPy/SciPy) or ``gpu`` (needs the ``gpu`` extra)."""
    workers: Annotated[int, Field(ge=1, le=256)] | None = None
    """FFT threads; none = every core this process may use."""

    @property
    def max_upsample(self) -> int:
        """The largest ``upsample`` this config can run with: the factor, or
        :data:`UPSAMPLE_AUTO_MAX` for ``auto`` (for checks made before the data are read)."""
        if isinstance(self.upsample, Upsample):
            if self.upsample is Upsample.AUTO:
                return UPSAMPLE_AUTO_MAX
            raise ValueError(f"engine.upsample: unknown choice {self.upsample!r}")
        return int(self.upsample)


class Stage2Remainder(StrEnum):
    """What stage 2 does with the part of the GD shifts that no constraint claims."""

    DISCARD = "discard"
    """Positions move by the affine, line and LPF components only (the paper's stage 2)."""
    APPLY = "apply"
    """That part (and what a weight below 1 leaves of a fitted class) also moves the positions,
    as plain GD without deforming the object: scan noise is corrected while the constrained
    classes converge instead of biasing them, and no class moves slower than plain GD."""


class PositionsConfig(_Strict):
    """The gradient-descent position update (EQ5)."""

    alpha_pos: Annotated[float, Field(gt=0, le=10)] = 1.0
    """Step size of the GD position update; (0, 10]."""
    max_step_px: Annotated[float, Field(gt=0, le=10)] | None = 0.5
    """Clip each raw GD step to this many object pixels per axis; none = no clipping."""
    stage2_remainder: Stage2Remainder = Stage2Remainder.APPLY
    """``apply``: the unclaimed (high-frequency) part of the GD shifts moves positions in stage 2
    too; ``discard``: only the constrained components do (the paper)."""
    min_counts_per_position: Annotated[float, Field(ge=0, le=1e12)] = 3000.0
    """On counted data, the fewest electrons per pattern (mean) for which the positions are
    refined; below it the run is refused with the reason (set ``mode = none``, or 0 here to
    refine anyway). Measured on MoS2 scans (20×20, default config): at ~900 e/pattern (1e4
    e/Å² at 0.3 Å steps) GD and iCGD both end farther from the truth than the nominal raster
    (jitter 0.137 → 0.32 / 0.73 Å; mixture 0.270 → 0.35 / 0.57 Å), at ~9000 they improve it."""
    noise_prior: bool = True
    """iCGD on counted data (``poisson`` noise model): move the part of the shifts that no
    constraint claims (the scan jitter) to its MAP estimate instead of its noisy per-position
    fit, with the jitter spread and the noise (Cramér–Rao bound from EQ5's Σ|g|²) estimated from
    the data (:mod:`icgd_core.constraints.noise`). No effect on noise-free data or in ``gd``."""


class ScheduleConfig(_Strict):
    """Iteration boundaries of the four stages (paper Fig. 7): ``0 ≤ A ≤ B ≤ C``."""

    A: Annotated[int, Field(ge=0, le=10**6)] = 50
    """End of stage 1 (ePIE, positions fixed)."""
    B: Annotated[int, Field(ge=0, le=10**6)] = 1850
    """End of stage 2 (constrained GD with object deformation)."""
    C: Annotated[int, Field(ge=0, le=10**6)] = 2150
    """End of stage 3 (plain GD whose accumulated shifts feed the HPF constraint)."""
    final: Annotated[int, Field(ge=0, le=10**6)] = 100
    """Stage 4 iterations: refine object and probe at the final positions."""

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.B < self.A:
            raise ValueError(f"schedule.B ({self.B}) must be ≥ schedule.A ({self.A})")
        if self.C < self.B:
            raise ValueError(f"schedule.C ({self.C}) must be ≥ schedule.B ({self.B})")
        return self

    @property
    def total(self) -> int:
        """Iterations of all four stages."""
        return self.C + self.final


class AffineConfig(_Strict):
    """Affine constraint (EQ6–EQ7)."""

    enabled: bool = True
    """Apply the affine constraint in stage 2."""
    weight: Annotated[float, Field(gt=0, le=50)] = 4.0
    """W_A: weight of the fitted affine component; (0, 50]."""


class LineConfig(_Strict):
    """Line constraint (EQ9) for flags and skips."""

    enabled: bool = True
    """Apply the line constraint in stage 2."""
    weight: Annotated[float, Field(gt=0, le=10)] = 0.5
    """W_L: weight of the per-row component; (0, 10]."""
    pieces_every: Annotated[int, Field(ge=1, le=10**6)] = 400
    """One more piece per row every this many stage-2 iterations (starting at one piece)."""
    max_pieces: Annotated[int, Field(ge=1, le=4096)] | None = None
    """Upper bound on the pieces per row; none = up to half the row length."""


class LPFConfig(_Strict):
    """Low-pass-filter constraint for smooth non-uniform distortion."""

    enabled: bool = True
    """Apply the LPF constraint in stage 2."""
    k_cut_invA: Annotated[float, Field(gt=0, le=100)] | None = None
    """Cut-off spatial frequency k_l in 1/Å; none = ``fraction`` × the first Bragg peak."""
    fraction: Annotated[float, Field(gt=0, lt=1)] = 0.5
    """k_l as a fraction of the first (nearest significant) Bragg peak of the object; (0, 1)."""


class LowFrequencySource(StrEnum):
    """Where the stage-4 positions take their spatial frequencies below k_l from."""

    STAGE2 = "stage2"
    """The positions at B (the paper: the LPF stage owns those frequencies)."""
    STAGE3 = "stage3"
    """The positions at C: stage 3's plain GD refines them once the jitter is corrected."""


class HPFConfig(_Strict):
    """High-pass-filter constraint for scan noise, applied once at iteration C."""

    enabled: bool = True
    """Apply the HPF constraint at the end of stage 3 (else stage 3 is skipped)."""
    low_frequencies: LowFrequencySource = LowFrequencySource.STAGE3
    """``stage2``: restart from B's low frequencies (paper); ``stage3``: keep stage 3's."""
    threshold: Annotated[float, Field(gt=1, le=1000)] = 5.0
    """Power above this multiple of its radial bin's mean marks a Bragg peak; (1, 1000]."""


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
