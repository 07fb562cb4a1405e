"""The sequential probe step follows the counts (``engine.probe_electrons``).

ePIE updates the probe at every position with weight β, so the probe is an exponential average
over about ``(2 − β) / β`` patterns and carries their shot noise (variance ``∝ β / (2 − β)``);
on dose-limited data the noise of the last positions then steers the next ones' shifts (on the
shared 1e5 e/Å² file the scan contracted through a long stage 2). The rule caps the step so
that the probe averages ``probe_electrons`` electrons.
"""

import dataclasses
import json

import numpy as np
import pytest

from icgd_core.config import PROBE_ELECTRONS, EngineConfig, ReconstructionConfig, UpdateMode
from icgd_core.engine import EpiePlan
from icgd_core.fft import fft2
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct


def _counted(sim, electrons_per_pattern: float, seed: int = 2) -> np.ndarray:
    patterns = dataset_from_simulation(sim).patterns.astype(np.float64)
    scale = electrons_per_pattern / patterns.sum(axis=(1, 2)).mean()
    return np.random.default_rng(seed).poisson(patterns * scale).astype(np.float32)


def test_the_step_is_capped_on_dose_limited_counts_and_says_why(sim_none_16):
    patterns = _counted(sim_none_16, 9000)
    per_pattern = float(patterns.sum(dtype=np.float64)) / patterns.shape[0]
    plan = EpiePlan(patterns, EngineConfig())
    expected = 2 * per_pattern / (per_pattern + PROBE_ELECTRONS)
    assert plan.beta_moving == pytest.approx(expected, rel=1e-12)
    assert 0.04 < plan.beta_moving < 0.06
    assert plan.beta == 0.2  # while the positions are fixed: nothing for the noise to steer
    assert "engine.probe_electrons" in plan.probe_step_note
    assert f"{expected:.3g}" in plan.probe_step_note


@pytest.mark.parametrize(
    ("electrons", "engine"),
    [
        (9e4, {}),  # enough electrons: the probe averages 8·10⁵ at 0.2
        (None, {}),  # uncounted intensities (fractions)
        (9000, {"probe_electrons": None}),
        (9000, {"update": UpdateMode.SIMULTANEOUS}),
        (9000, {"beta": 0.01}),  # already below the cap
    ],
    ids=["high-counts", "uncounted", "off", "simultaneous", "small-beta"],
)
def test_the_step_is_beta_elsewhere(sim_none_16, electrons, engine):
    if electrons is None:
        patterns = dataset_from_simulation(sim_none_16).patterns
    else:
        patterns = _counted(sim_none_16, electrons)
    config = EngineConfig(**engine)
    plan = EpiePlan(patterns, config)
    assert plan.beta == plan.beta_moving == config.beta
    assert plan.probe_step_note is None


def _spectrum_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between two probes' Fourier amplitudes, each normalised: free of the exact
    ambiguities of ptychography (a common phase, a common translation of probe and object, and
    the amplitude traded between them)."""
    fa, fb = np.abs(fft2(a)), np.abs(fft2(b))
    fa, fb = fa / np.linalg.norm(fa), fb / np.linalg.norm(fb)
    return float(np.linalg.norm(fa - fb))


def test_a_dose_limited_probe_carries_less_shot_noise(sim_none_16):
    """GD from the truth, two independent draws of 9000 electrons per pattern: the two
    probes' Fourier amplitudes differ by their shot noise alone (the bias of a finite run is
    common to both). Its variance goes as ``β / (2 − β)``, so the capped step (0.050) must
    leave about ``√((0.050 / 1.95) / (0.2 / 1.8)) ≈ 0.48`` of the difference at β = 0.2 (0.50
    measured); ≤ 0.6 allows for the object's noise, which the probe sees through both."""
    dataset = dataset_from_simulation(sim_none_16)
    dataset = dataclasses.replace(dataset, positions_nominal_A=dataset.positions_true_A)
    base = json.loads(sim_none_16.to_config().model_dump_json())
    base.update(mode="gd", schedule={"A": 1, "B": 60, "C": 60, "final": 0},
                calibration={"enabled": False})
    difference = {}
    for name, electrons in (("capped", PROBE_ELECTRONS), ("beta", None)):
        base["engine"]["probe_electrons"] = electrons
        config = ReconstructionConfig.model_validate(base)
        probes = [
            reconstruct(dataclasses.replace(dataset, patterns=_counted(sim_none_16, 9000, seed)),
                        config).probe
            for seed in (3, 4)
        ]
        difference[name] = _spectrum_distance(*probes)
    assert difference["capped"] <= 0.6 * difference["beta"], difference


def test_the_first_progress_report_says_the_step_is_capped(sim_none_16):
    dataset = dataset_from_simulation(sim_none_16)
    dataset = dataclasses.replace(dataset, patterns=_counted(sim_none_16, 9000))
    base = json.loads(sim_none_16.to_config().model_dump_json())
    base.update(mode="icgd", schedule={"A": 1, "B": 3, "C": 4, "final": 1},
                calibration={"enabled": False})
    messages: list[str] = []
    reconstruct(dataset, ReconstructionConfig.model_validate(base),
                callback=lambda r: messages.append(r.message) if r.message else None)
    assert any("engine.probe_electrons" in m for m in messages[:1]), messages
