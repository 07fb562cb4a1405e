"""What the io tests share: the experiment of the 16×16 simulated fixtures and their layout."""

import numpy as np

from icgd_core.config import ExperimentConfig

EXPERIMENT = ExperimentConfig(
    energy_eV=80e3, semiangle_mrad=30.0, detector_pixel_mrad=1.8975, scan_step_A=0.3
)
K = 48  # detector of the 16×16 fixtures


def frame_stack(sim) -> np.ndarray:
    """The simulation's patterns as a stack of (K, K) frames, scan order."""
    return np.asarray(sim.patterns).reshape(-1, K, K)


def detector_layout(dataset) -> np.ndarray:
    """A loaded dataset's patterns back in the detector's layout (centre in the middle)."""
    return np.fft.fftshift(dataset.patterns, axes=(1, 2))
