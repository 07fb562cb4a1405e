"""A defocused probe is held in stage 2 once the affine constraint has taken out the scale
that stage 1 left (``affine.probe = auto``: refined for ``affine.probe_free_iterations``, then
held).

With a defocused probe, a change of its defocus and a uniform scaling of the scan (with the
object) give nearly the same patterns. If stage 2 refines the probe while the affine
constraint amplifies the uniform part of every GD step (W_A = 4), the scan's scale follows the
probe's drift; held from A, the probe pins the scale where stage 1 left it. Ground truth from
the simulator's mixture (16 × 16 raster at 0.3 Å, sharp columns σ 0.15 Å on a 2× exit-wave
grid, 200 Å defocus, 1e5 e/Å² = 9000 electrons per position, seed 7; A 10 / B 60 / C 80 /
final 10; calibration off). Measured: the nominal raster's error is 0.262 Å RMS, of which the
affine part is 0.122 Å; refining the probe in stage 2 with the full step (β = 0.2) grew the
affine part to 0.31 Å (worse than doing nothing); with the step capped by the counts
(``engine.probe_electrons``, 0.050 here) the affine part ends at 0.050 Å held from A (scale
−2.1 %), 0.027 Å held after 20 free iterations (−0.55 %) and 0.023 Å refined throughout, which
is what ``auto`` does on a stage 2 shorter than its 100 free iterations (−0.03 %); kept
defocus 0.026 Å. Over the paper's long stage 2 a probe refined throughout lets the scale run
away (see :class:`~icgd_core.config.ProbeDuringAffine`), which the hold after the free
iterations stops.

The accuracy assertions are the issue's "never worse", for the whole error and for its affine
part: the class the constraint pools must end closer to the truth than the nominal raster.
"""

from __future__ import annotations

import numpy as np
import pytest

from icgd_core.config import NoiseModel, ProbeDuringAffine, ReconstructionConfig
from icgd_core.simulate import CrystalParams, ErrorCase, SimulationParams, simulate
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct
from icgd_core.workflow_stages import stage_table
from icgd_core.workflow_start import Stage2Probe, stage2_probe
from icgd_core.workflow_types import Stage

SCHEDULE = {"A": 10, "B": 60, "C": 80, "final": 10}


def _rms_A(error: np.ndarray) -> float:
    error = error - error.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


def _affine_part_A(error: np.ndarray, nominal_A: np.ndarray) -> float:
    """RMS of the least-squares affine field (in the nominal coordinates) of an error field."""
    design = np.column_stack([nominal_A - nominal_A.mean(axis=0), np.ones(len(nominal_A))])
    coef, *_ = np.linalg.lstsq(design, error, rcond=None)
    return _rms_A(design @ coef)


@pytest.fixture(scope="module")
def defocused():
    params = SimulationParams(
        scan_shape=(16, 16), crystal=CrystalParams(column_sigma_A=0.15), oversample=2,
        dose_e_per_A2=1e5, defocus_A=200.0,
    )
    sim = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(7))
    return sim, dataset_from_simulation(sim)


def _held(config: ReconstructionConfig, noise_model: NoiseModel) -> bool:
    return stage2_probe(config, noise_model).choice is ProbeDuringAffine.HOLD


def _run(sim, dataset, probe: ProbeDuringAffine, free_iterations: int | None = None, **engine):
    base = sim.to_config().model_dump(mode="json")
    base.update(schedule=SCHEDULE, calibration={"enabled": False}, mode="icgd")
    base["affine"]["probe"] = probe.value
    if free_iterations is not None:
        base["affine"]["probe_free_iterations"] = free_iterations
    base["engine"].update(engine)
    messages: list[str] = []
    config = ReconstructionConfig.model_validate(base)
    result = reconstruct(dataset, config,
                         callback=lambda r: messages.append(r.message) if r.message else None)
    return config, result, messages


@pytest.mark.slow
def test_a_defocused_probe_follows_the_scale_correction_and_the_scale_stays_put(defocused):
    sim, dataset = defocused
    true, nominal = dataset.positions_true_A, dataset.positions_nominal_A
    start = _rms_A(nominal - true)
    start_affine = _affine_part_A(nominal - true, nominal)

    config, auto, messages = _run(sim, dataset, ProbeDuringAffine.AUTO)
    assert _held(config, NoiseModel.POISSON)
    assert any("refined throughout this stage 2 of 50 iterations" in m for m in messages), messages
    assert _rms_A(auto.positions_final_A - true) < start
    auto_affine = _affine_part_A(auto.positions_final_A - true, nominal)
    assert auto_affine < start_affine

    # Held from A, the probe pins the scale that stage 1 left (−2.1 %): the free iterations
    # are what lets the affine constraint correct it (0.023 against 0.050 Å measured).
    _, held_from_a, _ = _run(sim, dataset, ProbeDuringAffine.AUTO, free_iterations=0)
    assert auto_affine < 0.6 * _affine_part_A(held_from_a.positions_final_A - true, nominal)

    # The failure that the step capped by the counts prevents on a short stage 2: refined with
    # the full step β = 0.2 (the probe averaging the noise of about 9 patterns), the probe
    # drags the scale along.
    _, refined, _ = _run(sim, dataset, ProbeDuringAffine.REFINE, probe_electrons=None)
    assert _affine_part_A(refined.positions_final_A - true, nominal) > start_affine


def test_auto_holds_only_a_defocused_probe_on_counted_data(defocused):
    """Noise-free data keep the probe refined at any defocus: on the shared 150 Å multislice
    file holding it ends at 0.062 Å where refining it reaches 0.0012 Å."""
    sim, _ = defocused
    base = sim.to_config().model_dump(mode="json")
    depth_A = 0.041757 / 0.030**2  # λ / α² at 80 keV, 30 mrad: 46 Å
    for defocus_A, held in ((0.0, False), (0.9 * depth_A, False), (1.1 * depth_A, True),
                            (-1.1 * depth_A, True)):
        base["experiment"]["defocus_A"] = defocus_A
        config = ReconstructionConfig.model_validate(base)
        assert _held(config, NoiseModel.POISSON) is held, defocus_A
        assert not _held(config, NoiseModel.AMPLITUDE), defocus_A
    base["experiment"]["defocus_A"] = 0.0
    base["affine"]["probe"] = "hold"
    config = ReconstructionConfig.model_validate(base)
    assert _held(config, NoiseModel.AMPLITUDE)
    base["mode"] = "gd"
    config = ReconstructionConfig.model_validate(base)
    assert not _held(config, NoiseModel.POISSON)


def test_the_hold_starts_after_the_free_iterations_and_ends_with_stage_2(defocused):
    """``Stage2Probe.holds``: stage 2's first ``free_iterations`` refine the probe, the rest of
    stage 2 holds it, and no other stage does; only ``hold`` holds."""
    base = defocused[0].to_config().model_dump(mode="json")
    base.update(schedule=SCHEDULE, mode="icgd")
    spans = {span.stage: span for span in stage_table(ReconstructionConfig.model_validate(base))}
    held = Stage2Probe(ProbeDuringAffine.HOLD, None, free_iterations=20)
    stage2 = spans[Stage.STAGE2]
    assert [held.holds(stage2, i) for i in (10, 29, 30, 59)] == [False, False, True, True]
    for stage, iteration in ((Stage.STAGE1, 5), (Stage.STAGE3, 70), (Stage.STAGE4, 85)):
        assert not held.holds(spans[stage], iteration), stage
    assert Stage2Probe(ProbeDuringAffine.HOLD, None).holds(stage2, 10)
    for other in (ProbeDuringAffine.REFINE, ProbeDuringAffine.KEEP_DEFOCUS):
        assert not Stage2Probe(other, None, free_iterations=20).holds(stage2, 40), other
    # The progress note says what this schedule's stage 2 (50 iterations) will do.
    for free, says in ((20, "refined for stage 2's first 20 iterations, then held to its end"),
                       (50, "refined throughout this stage 2 of 50 iterations"),
                       (0, "the probe is held during stage 2")):
        base["affine"]["probe_free_iterations"] = free
        resolved = stage2_probe(ReconstructionConfig.model_validate(base), NoiseModel.POISSON)
        assert (resolved.choice, resolved.free_iterations) == (ProbeDuringAffine.HOLD, free)
        assert resolved.note is not None
        assert says in resolved.note, resolved.note


def test_the_workflow_refines_the_probe_in_the_free_iterations_and_holds_it_after(defocused):
    """Stage 2 of A 10 / B 20, 30, 40 with 10 free iterations: the probe at B 20 differs from
    the probe at A (refined), and at B 30 and 40 it is the probe at B 20 to the bit (held)."""
    sim, dataset = defocused

    def probe_after(b: int) -> np.ndarray:
        base = sim.to_config().model_dump(mode="json")
        base.update(schedule={"A": 10, "B": b, "C": b, "final": 0},
                    calibration={"enabled": False}, mode="icgd")
        base["affine"].update(probe="auto", probe_free_iterations=10)
        base["hpf"]["enabled"] = False
        return reconstruct(dataset, ReconstructionConfig.model_validate(base)).probe

    at_a, at_20, at_30, at_40 = (probe_after(b) for b in (10, 20, 30, 40))
    assert not np.array_equal(at_a, at_20)
    assert np.array_equal(at_20, at_30)
    assert np.array_equal(at_20, at_40)


def _quadratic_change(before: np.ndarray, after: np.ndarray, pixel_size_A: float) -> float:
    """Weighted RMS (rad) over the aperture of the quadratic part of the spectra's phase
    change from ``before`` to ``after`` (probes centred at ``K//2``)."""
    a = np.fft.fft2(np.fft.ifftshift(before.astype(np.complex128)))
    b = np.fft.fft2(np.fft.ifftshift(after.astype(np.complex128)))
    weight = np.abs(a) * np.abs(b)
    used = weight > 1e-3 * weight.max()
    ky, kx = np.meshgrid(*(np.fft.fftfreq(n, pixel_size_A) for n in a.shape), indexing="ij")
    quadratic = np.stack([ky[used] ** 2, kx[used] ** 2, ky[used] * kx[used]], axis=1)
    design = np.column_stack([np.ones(used.sum()), ky[used], kx[used], quadratic])
    root = np.sqrt(weight[used])
    coef, *_ = np.linalg.lstsq(design * root[:, None],
                               np.angle(b * np.conj(a))[used] * root, rcond=None)
    fitted = quadratic @ coef[3:]
    return float(np.sqrt(np.sum(weight[used] * fitted**2) / np.sum(weight[used])))


def test_stage_2_keeps_the_probe_s_defocus_and_astigmatism(defocused):
    """The workflow applies ``keep_defocus`` in stage 2: from A to B the probe's quadratic phase
    changes by under a twentieth of what it does when refined the same way (float32 rounding
    of the complex64 probe is what is left)."""
    sim, dataset = defocused

    def probe_after(choice: ProbeDuringAffine, b: int) -> np.ndarray:
        base = sim.to_config().model_dump(mode="json")
        base.update(schedule={"A": 10, "B": b, "C": b, "final": 0},
                    calibration={"enabled": False}, mode="icgd")
        base["affine"]["probe"] = choice.value
        base["hpf"]["enabled"] = False
        return reconstruct(dataset, ReconstructionConfig.model_validate(base)).probe

    at_a = probe_after(ProbeDuringAffine.KEEP_DEFOCUS, 10)
    pixel_A = sim.pixel_size_A
    kept = _quadratic_change(at_a, probe_after(ProbeDuringAffine.KEEP_DEFOCUS, 40), pixel_A)
    refined = _quadratic_change(at_a, probe_after(ProbeDuringAffine.REFINE, 40), pixel_A)
    assert refined > 1e-3, refined
    assert kept < 0.05 * refined, (kept, refined)  # measured 0.0002 against 0.0116 rad
