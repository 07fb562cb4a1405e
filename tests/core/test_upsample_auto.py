"""``engine.upsample = auto`` (issue #11): the beyond-edge rule, its record, and the accuracy it
gives on simulated sharp columns, noise-free (it must choose 2) and dose-limited (it must
choose 1)."""

import numpy as np
import pytest
import zarr

from icgd_core.analysis import position_fisher, rms_position_bound_A
from icgd_core.config import (
    UPSAMPLE_AUTO_MAX,
    UPSAMPLE_AUTO_THRESHOLD,
    ConfigError,
    ReconstructionConfig,
    Upsample,
    example_config,
)
from icgd_core.engine import beyond_edge_counts, choose_upsample
from icgd_core.engine.upsampling import NOISE_FREE_MIN_FRACTION
from icgd_core.memory import check_job_memory, estimate_job_memory
from icgd_core.physics import Aberrations, make_probe
from icgd_core.results import write_results
from icgd_core.simulate import ErrorCase, transmission
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct

K = 32
BRIGHT_FIELD_PX = 6.0


def _radius(k: int) -> np.ndarray:
    f = np.fft.fftfreq(k) * k
    return np.hypot(f[:, None], f[None, :])


def _tail_pattern(level: float, slope: float) -> np.ndarray:
    """A mean pattern (zero frequency at [0, 0]): a bright disc and ``level · exp(slope (r −
    K/2))`` outside it."""
    r = _radius(K)
    return np.where(r <= BRIGHT_FIELD_PX, 100.0, level * np.exp(slope * (r - K / 2)))


def _added_pixels_sum(level: float, slope: float) -> float:
    """The tail summed over the pixels a 2K window has and the K-pixel detector has not."""
    wide = np.fft.fftfreq(2 * K) * 2 * K
    inside = (wide >= -K // 2) & (wide <= K // 2 - 1)
    added = ~(inside[:, None] & inside[None, :])
    return float(np.sum(level * np.exp(slope * (_radius(2 * K)[added] - K / 2))))


@pytest.mark.parametrize("slope", [-0.3, -0.05, 0.0])
def test_extrapolation_recovers_a_known_exponential_tail(slope):
    expected = _added_pixels_sum(2e-3, slope)
    got = beyond_edge_counts(_tail_pattern(2e-3, slope), BRIGHT_FIELD_PX)
    assert got == pytest.approx(expected, rel=1e-2)  # ring means of a convex fall-off


def test_a_rising_band_is_extrapolated_flat():
    """Noise can tilt the band upward; the fall-off is clipped at flat, never extrapolated up."""
    flat = _added_pixels_sum(2e-3, 0.0)
    got = beyond_edge_counts(_tail_pattern(2e-3, 0.2), BRIGHT_FIELD_PX)
    assert 0.3 * flat < got < 3 * flat


def _counted(ratio: float, rng: np.random.Generator) -> np.ndarray:
    """Poisson patterns whose expected beyond-edge counts S give ``S / √S = ratio``."""
    mean = _tail_pattern(1.0, -0.1)
    scale = ratio**2 / _added_pixels_sum(1.0, -0.1)
    return rng.poisson(scale * mean, size=(1000, K, K)).astype(np.float32)


@pytest.mark.parametrize(("ratio", "factor"), [(3 * UPSAMPLE_AUTO_THRESHOLD, UPSAMPLE_AUTO_MAX),
                                               (UPSAMPLE_AUTO_THRESHOLD / 3, 1)])
def test_counted_data_upsample_only_above_the_noise(ratio, factor):
    decision = choose_upsample(_counted(ratio, np.random.default_rng(3)), Upsample.AUTO,
                               bright_field_radius_px=BRIGHT_FIELD_PX)
    assert decision.counted
    assert decision.chosen
    assert decision.ratio == pytest.approx(ratio, rel=0.3)
    assert decision.factor == factor
    record = decision.as_dict()
    assert record["factor"] == factor
    assert record["rule"] == "auto"
    assert record["threshold"] == UPSAMPLE_AUTO_THRESHOLD
    assert f"auto: {factor}" in decision.message()


def test_counted_data_beyond_the_depth_of_field_keep_the_detector_grid():
    """Above the Rose criterion, but recorded 1.5 depths of field out of focus: the positions
    lie in the bright-field shadow image, and the finer grid would only fit noise."""
    patterns = _counted(3 * UPSAMPLE_AUTO_THRESHOLD, np.random.default_rng(3))
    decision = choose_upsample(patterns, Upsample.AUTO, bright_field_radius_px=BRIGHT_FIELD_PX,
                               defocus_over_depth=1.5)
    assert decision.ratio >= UPSAMPLE_AUTO_THRESHOLD
    assert decision.factor == 1
    assert decision.defocused
    record = decision.as_dict()
    assert record["kept_for_defocus"] is True
    assert record["defocus_over_depth_of_field"] == pytest.approx(1.5)
    assert "depth of field" in decision.message()
    # Within the depth of field the Rose criterion decides again.
    inside = choose_upsample(patterns, Upsample.AUTO, bright_field_radius_px=BRIGHT_FIELD_PX,
                             defocus_over_depth=0.9)
    assert (inside.factor, inside.defocused) == (UPSAMPLE_AUTO_MAX, False)
    # Noise-free data at any defocus: the coarse grid's bias is all there is to weigh.
    fraction = choose_upsample(patterns / 1e4 + 1e-7, Upsample.AUTO,
                               bright_field_radius_px=BRIGHT_FIELD_PX, defocus_over_depth=4.0)
    assert fraction.counted is False
    assert not fraction.defocused
    assert fraction.factor == UPSAMPLE_AUTO_MAX


@pytest.mark.parametrize(("fraction", "factor"), [(3 * NOISE_FREE_MIN_FRACTION, UPSAMPLE_AUTO_MAX),
                                                  (NOISE_FREE_MIN_FRACTION / 3, 1), (0.0, 1)])
def test_noise_free_data_upsample_when_the_edge_holds_enough_of_the_pattern(fraction, factor):
    mean = _tail_pattern(1.0, -0.1)
    tail = np.where(_radius(K) <= BRIGHT_FIELD_PX, 0.0, mean)
    disc = mean - tail
    # S / ΣI = fraction with S = level · (the tail summed beyond the edge)
    level = fraction * disc.sum() / (_added_pixels_sum(1.0, -0.1) - fraction * tail.sum())
    patterns = np.broadcast_to((disc + level * tail) / 3, (3, K, K)).astype(np.float32)
    decision = choose_upsample(patterns, Upsample.AUTO, bright_field_radius_px=BRIGHT_FIELD_PX)
    assert decision.counted is False
    assert decision.factor == factor
    if fraction:
        assert decision.ratio == pytest.approx(fraction, rel=0.05)


def test_an_integer_setting_is_kept():
    decision = choose_upsample(np.ones((2, K, K)), 3, bright_field_radius_px=BRIGHT_FIELD_PX)
    assert (decision.factor, decision.chosen) == (3, False)
    assert decision.as_dict()["rule"] == "fixed"


def test_memory_is_estimated_at_the_finest_grid_auto_may_choose():
    auto = example_config()
    assert auto.engine.upsample is Upsample.AUTO
    fixed = {u: auto.model_copy(update={"engine": auto.engine.model_copy(update={"upsample": u})})
             for u in (1, UPSAMPLE_AUTO_MAX)}
    shape = ((300, 300), (64, 64))
    assert estimate_job_memory(auto, *shape) == estimate_job_memory(fixed[UPSAMPLE_AUTO_MAX],
                                                                    *shape)
    coarse = estimate_job_memory(fixed[1], *shape).total
    fine = estimate_job_memory(auto, *shape).total
    assert coarse < fine
    with pytest.raises(ConfigError, match=r"^engine\.upsample: .*set engine\.upsample = 1") as e:
        check_job_memory(auto, *shape, (coarse + fine) // 2)
    assert e.value.field == "engine.upsample"
    check_job_memory(fixed[1], *shape, (coarse + fine) // 2)


# -- on simulated sharp columns -----------------------------------------------------------------

SCHEDULE = {"A": 5, "B": 30, "C": 38, "final": 5}


def _run(sim, upsample, reports=None):
    data = sim.to_config().model_dump(mode="json")
    data["schedule"] = SCHEDULE
    data["engine"]["upsample"] = upsample
    config = ReconstructionConfig.model_validate(data)
    callback = None if reports is None else reports.append
    return reconstruct(dataset_from_simulation(sim), config, callback=callback)


def _rms(result, sim) -> float:
    error = result.positions_final_A - sim.positions_true_A
    error -= error.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


def _crb_rms_A(sim) -> float:
    """Cramér–Rao bound (RMS over positions) of the scan at the simulator's own specimen and
    probe, on its exit-wave grid: the spread any unbiased position estimate has at this dose."""
    p = sim.params
    k_wide, pixel = p.detector_px * p.oversample, sim.pixel_size_A / p.oversample
    probe = make_probe(k_wide, p.energy_eV, p.semiangle_mrad, p.pixel_invA,
                       Aberrations(C10_A=-p.defocus_A), total_intensity=p.electrons_per_position)
    lo = sim.positions_true_A.min(axis=0) - (k_wide // 2 + 4) * pixel
    shape = np.ceil((np.ptp(sim.positions_true_A, axis=0) + (k_wide + 8) * pixel) / pixel)
    iy, ix = np.meshgrid(*(np.arange(int(n) + 1) for n in shape), indexing="ij")
    obj = transmission(np.stack([iy, ix], axis=-1) * pixel + lo, p.crystal)
    fisher = position_fisher(obj, probe, sim.positions_true_A, lo, pixel,
                             detector_px=p.detector_px)
    return rms_position_bound_A(fisher)


def _sharp(make_simulation, dose):
    return make_simulation(ErrorCase.MIXTURE, scan_shape=(12, 12), detector_px=64, dose=dose,
                           oversample=2, column_sigma_A=0.15, seed=4)


def test_auto_upsamples_sharp_noise_free_data_and_records_why(make_simulation, tmp_path):
    sim = _sharp(make_simulation, None)
    reports = []
    auto = _run(sim, "auto", reports)
    assert auto.upsample["factor"] == UPSAMPLE_AUTO_MAX
    assert auto.upsample["rule"] == "auto"
    assert auto.probe.shape == (2 * 64, 2 * 64)
    messages = [r.message for r in reports if r.message]
    assert len(messages) == 1
    assert messages[0].startswith(f"engine.upsample auto: {UPSAMPLE_AUTO_MAX} ")
    # Noise-free: no spread to allow for. The auto run is the run at 2 (same grid, same
    # stream); the coarse grid is biased by the scattering it cannot hold.
    fixed = {1: _rms(_run(sim, 1), sim), UPSAMPLE_AUTO_MAX: _rms(auto, sim)}
    assert fixed[UPSAMPLE_AUTO_MAX] < 0.7 * fixed[1]
    root = zarr.open_group(str(write_results(auto, tmp_path / "r.zarr")), mode="r")
    recorded = root.attrs["upsample"]
    assert recorded["factor"] == UPSAMPLE_AUTO_MAX
    assert recorded["counted"] is False
    assert recorded["ratio"] >= recorded["threshold"] == NOISE_FREE_MIN_FRACTION


def test_auto_keeps_the_detector_grid_on_dose_limited_data(make_simulation):
    sim = _sharp(make_simulation, 1e5)  # 9000 electrons per position
    auto = _run(sim, "auto")
    assert auto.upsample["factor"] == 1
    assert auto.upsample["counted"] is True
    assert auto.upsample["ratio"] < UPSAMPLE_AUTO_THRESHOLD
    assert auto.probe.shape == (64, 64)
    # The auto run is the run at 1. Two estimates closer than the Cramér–Rao spread cannot be
    # told apart at this dose: auto must be no worse than 2 beyond it.
    assert _rms(auto, sim) <= _rms(_run(sim, UPSAMPLE_AUTO_MAX), sim) + _crb_rms_A(sim)


def test_auto_keeps_the_detector_grid_on_counted_data_out_of_focus(make_simulation):
    """200 Å defocus (4.3 depths of field λ/α² at 80 keV, 30 mrad), 1e6 e/Å²: enough scattering
    beyond the edge for the Rose criterion, but the finer grid ends farther from the truth
    (measured: 0.042 Å at 1, 0.054 Å at 2; seeds 7 and 1: 0.040 / 0.056 and 0.040 / 0.048 Å;
    at A 10 / B 60 / C 80 / final 10, 0.040–0.042 against 0.054–0.062 Å over the three). With
    EQ5's denominator over the whole window (``positions.denominator = window``) the finer
    grid's step fell short by the share of ``g`` beyond the detector and it ended at 0.098 Å,
    more than the Cramér–Rao spread of the positions (0.026 Å) behind; with the least-squares
    step it is behind by less than that spread, but on every seed and schedule measured."""
    sim = make_simulation(ErrorCase.MIXTURE, scan_shape=(16, 16), detector_px=64, dose=1e6,
                          oversample=2, column_sigma_A=0.15, seed=4, defocus_A=200.0)
    reports = []
    auto = _run(sim, "auto", reports)
    assert auto.upsample["factor"] == 1
    assert auto.upsample["kept_for_defocus"] is True
    assert auto.upsample["ratio"] >= UPSAMPLE_AUTO_THRESHOLD
    assert any("depth of field" in r.message for r in reports if r.message)
    finer = _run(sim, UPSAMPLE_AUTO_MAX)
    assert _rms(auto, sim) < _rms(finer, sim)
