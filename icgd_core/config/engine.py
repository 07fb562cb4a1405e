"""The ePIE engine (``engine``): device, precision, noise model, upsampling."""

from enum import StrEnum
from typing import Annotated

from pydantic import Field

from icgd_core.config._base import _Strict

__all__ = [
    "PROBE_ELECTRONS",
    "UPSAMPLE_AUTO_MAX",
    "UPSAMPLE_AUTO_THRESHOLD",
    "Device",
    "EngineConfig",
    "NoiseModel",
    "Precision",
    "UpdateMode",
    "Upsample",
]


class Device(StrEnum):
    """Where the engine runs."""

    CPU = "cpu"
    GPU = "gpu"


class Precision(StrEnum):
    """Floating-point precision of the bulk arrays."""

    SINGLE = "complex64"
    DOUBLE = "complex128"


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


class UpdateMode(StrEnum):
    """How a pass applies the object and probe updates of its positions."""

    SEQUENTIAL = "sequential"
    """ePIE: each position meets the object and probe that every earlier one left (batches of
    windows that do not overlap, an exact regrouping of that order)."""
    SIMULTANEOUS = "simultaneous"
    """Large batches whose windows may overlap: each batch's updates are summed and
    normalised by the summed illumination (the mini-batch update of LSQ-ML, Odstrčil et al.
    2018); fills a GPU."""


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


PROBE_ELECTRONS = 3.5e5
"""Default of :attr:`EngineConfig.probe_electrons`. Measured on the shared MoS2 files from the
truth with the noise-free object and plain GD: at 9000 electrons per pattern (1e5 e/Å²) a
step of 0.2 (the probe averaging about 80 000 electrons) contracted the scan by 0.2 % per 100
passes, steadily, and 0.05 (350 000 electrons) did not, nor did a fixed probe; at 90 000
electrons (1e6 e/Å²) 0.2 (810 000) converges. Below ``PROBE_ELECTRONS / 9`` electrons per
pattern (39 000) the step falls below 0.2."""


class EngineConfig(_Strict):
    """The ePIE engine."""

    alpha: Annotated[float, Field(gt=0, le=2)] = 1.0
    """ePIE object step size α; (0, 2]."""
    beta: Annotated[float, Field(ge=0, le=2)] = 0.2
    """ePIE probe step size β; 0 keeps the probe fixed; [0, 2] (dense scans want ≤ 0.25). On
    counted data the step while positions move may be smaller (:attr:`probe_electrons`)."""
    probe_electrons: Annotated[float, Field(gt=0, le=1e12)] | None = PROBE_ELECTRONS
    """Fewest electrons the sequential probe update averages over while GD moves the
    positions, on counted data; none = ``beta`` throughout. ePIE's probe is an exponential
    average of per-position estimates with weight β, so it holds the shot noise of about
    ``(2 − β) / β`` patterns, which then steers the next positions' shifts (on dose-limited data
    the scan contracts through a long stage 2, see :data:`PROBE_ELECTRONS`). With ``C``
    electrons per pattern the step becomes ``min(beta, 2C / (C + probe_electrons))`` in the
    stages that move the positions; stage 1 keeps ``beta``. ``update = simultaneous`` (which
    sums the probe update over each batch) and uncounted data keep ``beta``. (0, 1e12]."""
    probe_update_start: Annotated[int, Field(ge=0)] = 1
    """First iteration at which the probe is updated."""
    batch_size: Annotated[int, Field(ge=1, le=65536)] | None = None
    """Largest batch of positions processed at once; [1, 65536]; none = as large as the work
    buffers allow: ``sequential`` 2²⁰ window pixels (256 windows of 64²), ``simultaneous`` on
    the CPU 2¹⁷ (32 windows of 64², cache-sized: the fastest per pass), on a GPU 2²⁸ (all
    16384 positions of a 128² scan at 128²). With ``update = sequential`` a batch holds
    positions whose windows do not overlap (the result is the same for any size); with
    ``simultaneous`` it is the mini-batch, whose windows may overlap: smaller batches update
    object and probe more often per pass (faster convergence per iteration), larger ones fill
    a device."""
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
    pattern. Counted data recorded with the probe defocused beyond its depth of field λ/α²
    keep the detector's grid (their positions lie in the bright-field shadow image; measured
    in :mod:`icgd_core.engine.upsampling`). The memory check assumes 2 for ``auto``. An
    integer fixes it; [1, 4]; costs about ``upsample²`` in time."""
    device: Device = Device.CPU
    """``cpu`` (NumPy/SciPy) or ``gpu`` (CuPy on a CUDA device: the ``gpu`` extra, ``pip
    install 'icgd[gpu]'``; runs ``update = simultaneous`` only). A plan for ``gpu`` without
    CuPy or a device is refused, naming this field."""
    update: UpdateMode = UpdateMode.SEQUENTIAL
    """``sequential`` (ePIE, the reference: every position meets the estimates the previous
    one left; CPU only) or ``simultaneous`` (mini-batches of ``batch_size`` positions in
    random order, windows may overlap: per batch ``O += α Σ conj(P_i) χ_i / ((1 − γ) Σ|P_i|²
    + γ max Σ|P_i|²)`` and ``P += β Σ S₋f[conj(O_i) χ_i] / ((1 − γ) Σ|O_i|² + γ max
    Σ|O_i|²)``, γ = 0.1, the rPIE-regularised mini-batch update of LSQ-ML, Odstrčil et al.,
    Opt. Express 26 (2018) 3108; the GD position sums are those of ``sequential`` for the
    estimates each batch starts from). ``simultaneous`` is the GPU engine; on the CPU it runs
    the same code through NumPy (there 1.1–1.4 × the sequential pass's time). On a 16 × 16
    noise-free simulation with 0.4 px position errors, 60 passes leave 0.014–0.029 px with
    batches of 16 to all 256 positions, against 0.027 px sequential."""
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
