"""The GD position update, the stage schedule and the four constraints."""

from enum import StrEnum
from typing import Annotated, Self

from pydantic import Field, model_validator

from icgd_core.config._base import _Strict

__all__ = [
    "AffineConfig",
    "HPFConfig",
    "LPFConfig",
    "LineConfig",
    "LowFrequencySource",
    "PositionsConfig",
    "ProbeDuringAffine",
    "ScheduleConfig",
    "Stage2Remainder",
    "StepDenominator",
    "Stopping",
]


class Stage2Remainder(StrEnum):
    """What stage 2 does with the part of the GD shifts that no constraint claims."""

    DISCARD = "discard"
    """Positions move by the affine, line and LPF components only (the paper's stage 2)."""
    APPLY = "apply"
    """That part (and what a weight below 1 leaves of a fitted class) also moves the positions,
    as plain GD without deforming the object: scan noise is corrected while the constrained
    classes converge instead of biasing them, and no class moves slower than plain GD."""
    POSTERIOR = "posterior"
    """As ``apply``, but on counted data with ``noise_prior`` each step moves the unclaimed part
    toward its posterior mean under the jitter prior (the prior as a regulariser,
    :func:`icgd_core.constraints.jitter_map_step`) instead of its per-position fit; elsewhere
    as ``apply``. Applied in full, that part follows the object's fit to the same noise and
    random-walks through a long stage 2: on a simulated 16×16 scan of sharp columns in focus at
    1e5 e/Å² (one position's Cramér–Rao spread ~0.15 Å), after 300 stage-2 iterations the part
    of the error no affine map explains is 0.44 Å under ``apply`` and 0.21 Å here (nominal
    0.25 Å); with the paper's schedule, 4 seeds, 0.48 / 0.53 / 1.23 / 0.65 Å under ``apply``,
    0.27 / 0.91 / 0.96 / 0.28 Å here (nominal 0.22–0.31 Å; the affine part drifts in both).
    Not the default: it slows the approach on a short stage 2, where the shrinkage at C alone
    does better (20×20 at 1e5 e/Å², stage 2 of 80 iterations: 0.094 against 0.083 Å;
    simulated 16×16 in focus at 1e6 e/Å², stage 2 of 50: 0.113 against 0.097 Å), and on the
    shared files with a stage 2 of 70 iterations it gains at most 0.006 Å (1e6 e/Å² 0.044 →
    0.038 Å)."""


class StepDenominator(StrEnum):
    """Which frequencies of the model window EQ5's denominator ``Σ|g|²`` counts.

    With ``engine.upsample > 1`` the window holds frequencies beyond the detector, where the
    exit-wave correction ``χ`` is zero; the numerator sees only the measured frequencies, the
    full denominator all of them, so the step falls short by the share of ``g``'s energy
    beyond the detector (0.22 on the shared 1e6 e/Å² file at upsample 2). With upsample 1
    both choices are the same step to the bit."""

    AUTO = "auto"
    """``measured`` in ``icgd``, ``window`` in ``gd``, which stays the paper's conventional GD
    (EQ5 as written), the baseline the protocol is compared with."""
    MEASURED = "measured"
    """The measured frequencies only: the least-squares step of the data. Their share is
    estimated each pass from 16 windows (:func:`icgd_core.engine.measured_fraction`). Measured
    with the default config otherwise (A 10 / B 80 / C 110 / final 10, upsample 2 chosen):
    shared in-focus 1e6 e/Å² file 0.0355 against 0.0442 Å (the affine part converges at upsample
    1's pace: 0.017 against 0.030 Å); noise-free 0.0049 against 0.0046 Å, 0.008 against 0.012 Å
    after 50 stage-2 iterations; noise-free 150 Å file 0.0011 against 0.0013 Å, 0.008 against
    0.034 Å after 30. On the noise-free sharp-column tests (20×20, upsample 2) iCGD is unchanged
    (shear 0.0027 Å) while plain GD gains most (0.011 → 0.0079 Å)."""
    WINDOW = "window"
    """Every frequency of the window (EQ5 as written)."""


class PositionsConfig(_Strict):
    """The gradient-descent position update (EQ5)."""

    alpha_pos: Annotated[float, Field(gt=0, le=10)] = 1.0
    """Step size of the GD position update; (0, 10]."""
    max_step_px: Annotated[float, Field(gt=0, le=10)] | None = 0.5
    """Clip each raw GD step to this many object pixels per axis; none = no clipping."""
    denominator: StepDenominator = StepDenominator.AUTO
    """Which frequencies EQ5's ``Σ|g|²`` counts with ``engine.upsample > 1``: ``measured`` (the
    detector's: the least-squares step), ``window`` (all, EQ5 as written), ``auto`` (measured
    in ``icgd``, window in ``gd``); see :class:`StepDenominator`."""
    stage2_remainder: Stage2Remainder = Stage2Remainder.APPLY
    """``apply``: the unclaimed (high-frequency) part of the GD shifts moves positions in stage 2
    too; ``posterior``: on counted data toward its posterior mean (for a long stage 2 at low
    dose, see :class:`Stage2Remainder`); ``discard``: only the constrained components do (the
    paper)."""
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
    the data (:mod:`icgd_core.constraints.noise`): at C, and in stage 2 too under
    ``stage2_remainder = posterior``. No effect on noise-free data or in ``gd``."""


class Stopping(StrEnum):
    """What ends a stage: its count in the schedule, or measured convergence."""

    FIXED = "fixed"
    """Every stage runs its count: ``[0, A)``, ``[A, B)``, ``[B, C)``, then ``final`` (paper)."""
    CONVERGED = "converged"
    """Each stage ends once its criterion holds (after ``min_stage_iterations``), at the latest
    after its count; the next stage starts there, so the counts are upper bounds on each
    stage's length. The criteria are tested every ``window`` iterations: with positions fixed
    (stage 1, stage 4) the error's relative decrease per iteration below ``error_decrease``;
    with positions moving (stages 2 and 3) the positions' drift (their net change per window,
    less its mean translation and what fluctuates from window to window) times the iterations
    left to the stage's bound below ``shift_tol_A``, at two tests in a row. A slow drift is
    progress (on noise-free data the positions approach the truth at ~3e-5 Å per iteration
    long after the update looks small), so it is assumed to keep its pace to the bound."""


class ScheduleConfig(_Strict):
    """Iteration boundaries of the four stages (paper Fig. 7): ``0 ≤ A ≤ B ≤ C``; under
    ``stopping = converged`` the lengths ``A``, ``B − A``, ``C − B`` and ``final`` are upper
    bounds."""

    A: Annotated[int, Field(ge=0, le=10**6)] = 50
    """End of stage 1 (ePIE, positions fixed)."""
    B: Annotated[int, Field(ge=0, le=10**6)] = 1850
    """End of stage 2 (constrained GD with object deformation)."""
    C: Annotated[int, Field(ge=0, le=10**6)] = 2150
    """End of stage 3 (plain GD whose accumulated shifts feed the HPF constraint)."""
    final: Annotated[int, Field(ge=0, le=10**6)] = 100
    """Stage 4 iterations: refine object and probe at the final positions."""
    stopping: Stopping = Stopping.FIXED
    """``fixed``: every stage runs its count (the paper); ``converged``: a stage ends when its
    measured convergence criterion holds, its count an upper bound (see :class:`Stopping`).
    Measured on the shared files (A 10 / B 150 / C 200 / final 10): noise-free, ``converged``
    ran 182 iterations (stage 2 to 141, stage 3 to 172) and ended at 0.0037 Å from the truth,
    ``fixed`` 210 and 0.00353 Å (0.00353–0.00354 over three seeds); at 1e5 e/Å² the noise's
    slow wander reads as drift and ``converged`` runs the counts (0.0867 Å both). Not the same
    accuracy within the spread, so ``fixed`` is the default."""
    min_stage_iterations: Annotated[int, Field(ge=1, le=10**6)] = 20
    """``converged``: the fewest iterations of a stage before it may end early (a stage with a
    smaller count runs its count); [1, 10⁶]. Twenty: two windows, the fewest that show a
    decay."""
    window: Annotated[int, Field(ge=1, le=1000)] = 10
    """``converged``: iterations per convergence test; [1, 1000]. Ten: a net change over ten
    iterations averages the iteration-to-iteration jitter of the updates (on the shared 1e5
    e/Å² file, after 80 iterations, the update is 7–8 mÅ RMS per iteration while the net
    change over ten is under 2 mÅ per iteration)."""
    error_decrease: Annotated[float, Field(gt=0, lt=1)] = 1e-2
    """``converged``, stages with fixed positions: the error's mean relative decrease per
    iteration over a window, ``(e[t−window] − e[t]) / (window · e[t])``, below which the stage
    ends; (0, 1). 1 %: on noise-free data the error keeps falling by about that much per
    iteration for long (a 16 × 16 simulation: 3.6 % after 20 iterations of stage 1, 1.1 %
    after 40), where the object has what the positions need; with counting noise it is flat
    within a few iterations (the shared 1e5 e/Å² file: under 0.1 % after 3)."""
    shift_tol_A: Annotated[float, Field(gt=0, le=1)] = 1e-3
    """``converged``, stages that move positions: the motion still to come (Å RMS, the drift
    kept to the stage's bound) below which the stage ends; (0, 1] Å. 1 mÅ: a fifth of the
    0.005 Å the shared noise-free data reach, so a run that stops here ends within about that
    of one that runs its counts."""

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.B < self.A:
            raise ValueError(f"schedule.B ({self.B}) must be ≥ schedule.A ({self.A})")
        if self.C < self.B:
            raise ValueError(f"schedule.C ({self.C}) must be ≥ schedule.B ({self.B})")
        return self

    @property
    def total(self) -> int:
        """Iterations of all four stages (under ``converged``: at most)."""
        return self.C + self.final


class ProbeDuringAffine(StrEnum):
    """Whether ``icgd``'s stage 2 (the affine, line and LPF constraints) also refines the probe."""

    AUTO = "auto"
    """``hold`` (after stage 2's first ``affine.probe_free_iterations``) on counted data (the
    ``poisson`` noise model) when the probe is defocused beyond its depth of field
    (``|defocus| > λ / α²``), else ``refine``. With a defocused probe a change of its defocus
    and a uniform scaling of the scan (with the object) give nearly the same patterns. Through
    the paper's 1800 stage-2 iterations on counted data, a probe refined throughout and the
    scan's scale drift together and then run away: on a Poisson sample of the shared 150 Å
    multislice file at 1e6 e/Å² (grid of the detector, A 10) the scale went −0.25 % at
    iteration 100, −0.9 % at 800, −9 % at 1000, −20 % at the end, 0.82 Å RMS (nominal
    0.343 Å). Held from A, the probe keeps the scale that stage 1 left (+3.1 %) through stage
    2, which stage 3 then has to mend (0.028 Å at the end; 0.073 Å with A 10 / B 80 / C 110 /
    final 10, where stage 3 is too short for it). Refined for stage 2's first 100 iterations,
    the probe lets the affine constraint take that scale out (within 30–40 iterations at 1e5
    and 1e6 e/Å²), and held from there the scale stays put (−0.18 % from iteration 200 to B):
    0.0164 Å at the end at 1e6 e/Å², 0.0427 Å at 1e5 (held from A: 0.047 Å; refined
    throughout: 0.043 Å), and on the short schedule whatever refining gives (0.015 / 0.042
    Å). Noise-free data keep the probe refined: on the shared 150 Å file refined ends at
    0.0012 Å, held from A at 0.062 Å."""
    HOLD = "hold"
    """The probe is refined for stage 2's first ``affine.probe_free_iterations``, then stays
    as it is to stage 2's end, and is refined again from stage 3 on."""
    REFINE = "refine"
    """The probe is refined in stage 2 as in every other stage (the paper)."""
    KEEP_DEFOCUS = "keep_defocus"
    """The probe is refined wherever positions move (stages 2 and 3), but what each pass
    changes of its defocus and two-fold astigmatism (the quadratic phase of its spectrum,
    which mimics a scaling or shear of the scan) is taken off again
    (:func:`icgd_core.engine.keep_quadratic_phase`). On a Poisson sample of the shared 150 Å
    file at 1e6 e/Å² (A 10) it brought the scale from stage 1's +3.1 % down slowly (+1.5 % at
    iteration 100, +0.2 % at 1000) without the runaway of ``refine``: 0.020 Å with the paper's
    schedule. But the quadratic phase is not what drives that runaway: refined freely for
    stage 2's first 100 iterations and then kept, the probe let the scale run away as a
    refined one does (−0.7 % at iteration 800, −6.9 % at 1200, 0.62 Å at the end). At 1e5
    e/Å² it holds the scale at +1.3 % to the end (0.070 Å), and on the short schedule A 10 /
    B 80 / C 110 / final 10 it ends at 0.061 / 0.096 Å (1e6 / 1e5 e/Å²); ``auto`` does
    better on all four."""


class AffineConfig(_Strict):
    """Affine constraint (EQ6–EQ7)."""

    enabled: bool = True
    """Apply the affine constraint in stage 2."""
    weight: Annotated[float, Field(gt=0, le=50)] = 4.0
    """W_A: weight of the fitted affine component; (0, 50]."""
    probe: ProbeDuringAffine = ProbeDuringAffine.AUTO
    """Whether ``icgd``'s stage 2 refines the probe: ``auto`` holds it after
    :attr:`probe_free_iterations` on counted data when the defocus exceeds the probe's depth
    of field λ/α² (there a defocus change and a scan scaling look alike, and over a long stage
    2 the scale follows the probe's drift; see :attr:`ProbeDuringAffine.AUTO` for the
    measurements), else refines it; ``hold``; ``refine`` (the paper); ``keep_defocus``."""
    probe_free_iterations: Annotated[int, Field(ge=0, le=10**6)] = 100
    """Under ``hold`` (and ``auto`` where it holds): stage 2's first iterations, in which the
    probe is still refined; [0, 10⁶]. Long enough for the affine constraint to take out the
    scale that stage 1 leaves, which needs the probe to follow (30–40 iterations on the
    shared 150 Å file with Poisson noise at 1e5 and 1e6 e/Å²), and short of the hundreds over
    which a refined probe and the scale drift together; 0 holds the probe from A."""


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
