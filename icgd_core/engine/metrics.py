"""Figures of merit for reconstructions: the Fourier error and phase agreement with a truth."""

import numpy as np

__all__ = ["fourier_error", "phase_correlation", "remove_plane", "scan_mask"]


def fourier_error(amplitudes: np.ndarray, model_amplitudes: np.ndarray) -> float:
    """``Σ(|Ψ| − √I)² / Σ I`` for measured ``√I`` and model ``|Ψ|`` of the same shape."""
    a = np.asarray(amplitudes, dtype=np.float64)
    m = np.asarray(model_amplitudes, dtype=np.float64)
    if a.shape != m.shape:
        raise ValueError(f"model_amplitudes: shape {m.shape} differs from {a.shape}")
    return float(np.sum((m - a) ** 2) / np.sum(a**2))


def scan_mask(
    shape: tuple[int, int],
    origin_A: np.ndarray,
    pixel_size_A: float,
    positions_A: np.ndarray,
    *,
    inset_A: float = 0.0,
) -> np.ndarray:
    """Object pixels inside the positions' bounding box shrunk by ``inset_A`` (bool ``shape``)."""
    positions = np.asarray(positions_A, dtype=np.float64)
    low = positions.min(axis=0) + inset_A
    high = positions.max(axis=0) - inset_A
    y = origin_A[0] + np.arange(shape[0]) * pixel_size_A
    x = origin_A[1] + np.arange(shape[1]) * pixel_size_A
    in_y = (y >= low[0]) & (y <= high[0])
    in_x = (x >= low[1]) & (x <= high[1])
    return in_y[:, None] & in_x[None, :]


def remove_plane(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``values`` minus its least-squares plane ``a + b·iy + c·ix`` fitted over ``mask``."""
    iy, ix = np.nonzero(mask)
    design = np.column_stack([np.ones(iy.size), iy, ix])
    coeffs, *_ = np.linalg.lstsq(design, values[iy, ix].astype(np.float64), rcond=None)
    gy, gx = np.indices(values.shape)
    return values - (coeffs[0] + coeffs[1] * gy + coeffs[2] * gx)


def phase_correlation(phase: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> float:
    """Pearson correlation over ``mask`` of two phase maps after removing offset and ramp.

    Offset and linear ramp are the ambiguities of ptychography (and of a sub-pixel shift of the
    whole reconstruction); they are removed from both maps first.
    """
    if phase.shape != reference.shape or mask.shape != phase.shape:
        raise ValueError(
            f"phase, reference, mask: shapes {phase.shape}, {reference.shape}, {mask.shape} differ"
        )
    a = remove_plane(phase, mask)[mask]
    b = remove_plane(reference, mask)[mask]
    a = a - a.mean()
    b = b - b.mean()
    return float(np.dot(a, b) / np.sqrt(np.dot(a, a) * np.dot(b, b)))
