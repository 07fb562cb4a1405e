"""The separable Hann window on a scan grid, and its exact derivative."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def _hann_1d(n: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``sin²(π (i + ½) / n)`` and its derivative per index step (positive everywhere)."""
    t = np.pi * (np.arange(n) + 0.5) / n
    return np.sin(t) ** 2, np.pi / n * np.sin(2.0 * t)


def hann_window(ny: int, nx: int) -> npt.NDArray[np.float64]:
    """``(ny, nx)`` separable Hann window, half-sample symmetric, > 0 on every point."""
    wy, _ = _hann_1d(ny)
    wx, _ = _hann_1d(nx)
    window: npt.NDArray[np.float64] = wy[:, None] * wx[None, :]
    return window


def hann_window_gradient(ny: int, nx: int) -> tuple[np.ndarray, np.ndarray]:
    """``(∂W/∂iy, ∂W/∂ix)`` of :func:`hann_window`, each ``(ny, nx)``."""
    wy, dwy = _hann_1d(ny)
    wx, dwx = _hann_1d(nx)
    return dwy[:, None] * wx[None, :], wy[:, None] * dwx[None, :]
