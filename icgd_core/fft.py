"""FFT conventions: orthonormal 2D transforms over the last two axes, via ``scipy.fft``.

Orthonormal scaling keeps Parseval exact (``Σ|ψ|² = Σ|Ψ|²``), so a probe normalised in real space
carries the same number of electrons as its diffraction pattern.
"""

import os

import numpy as np
import scipy.fft

__all__ = ["default_workers", "fft2", "fftfreq_grid", "ifft2"]


def default_workers() -> int:
    """Threads for batched FFTs: every core this process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)


def fft2(a: np.ndarray, *, workers: int = 1, out: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal forward FFT over the last two axes (zero frequency at index 0)."""
    result = scipy.fft.fft2(a, norm="ortho", workers=workers, overwrite_x=False)
    if out is None:
        return result
    out[...] = result
    return out


def ifft2(a: np.ndarray, *, workers: int = 1, out: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal inverse FFT over the last two axes."""
    result = scipy.fft.ifft2(a, norm="ortho", workers=workers, overwrite_x=False)
    if out is None:
        return result
    out[...] = result
    return out


def fftfreq_grid(shape: tuple[int, int], spacing: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Spatial frequencies ``(ky, kx)`` (cycles per unit of ``spacing``), broadcastable 2D."""
    ky = np.fft.fftfreq(shape[0], d=spacing)[:, None]
    kx = np.fft.fftfreq(shape[1], d=spacing)[None, :]
    return ky, kx
