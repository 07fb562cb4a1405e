"""The FFT module: every transform of the core goes through it, via ``scipy.fft`` (pocketfft).

The convention is orthonormal 2D transforms over the last two axes, zero frequency at index 0:
orthonormal scaling keeps Parseval exact (``Σ|ψ|² = Σ|Ψ|²``), so a probe normalised in real
space carries the same number of electrons as its diffraction pattern. Spectral analyses whose
thresholds are stated on unnormalised sums (a power spectrum's round-off floor) ask for
``norm="backward"`` explicitly.

:func:`fft2_inplace` is the engine's transform of small windows, called four times per scan
position: ``scipy.fft``'s dispatch and argument checks cost about 5–10 µs a call there, as much
as a third of a 64 × 64 transform. It calls the same pocketfft kernel that ``scipy.fft`` runs
through its compiled binding directly, once an import-time check has shown that binding to give
``scipy.fft.fft2``'s result in place; otherwise it goes through ``scipy.fft``.
"""

import importlib
import os
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import scipy.fft

__all__ = [
    "Norm",
    "dctn",
    "default_workers",
    "fft2",
    "fft2_inplace",
    "fft2_xp",
    "fftfreq",
    "fftfreq_grid",
    "fftshift",
    "idctn",
    "ifft2",
    "ifftshift",
]

Norm = Literal["ortho", "backward"]
"""``ortho`` (the convention) or ``backward`` (unscaled forward, ``1/n`` inverse: NumPy's
default, for sums stated in those units)."""

_ORTHO = 1
"""pocketfft's normalisation code for ``norm="ortho"`` (both directions)."""

_AXES = (-2, -1)


def _checked_binding():
    """pocketfft's ``c2c(a, axes, forward, inorm, out, nthreads)`` as ``scipy.fft`` calls it, if
    this SciPy has it and it transforms in place exactly as ``scipy.fft.fft2`` does; else none."""
    try:
        from scipy.fft._pocketfft import pypocketfft

        c2c = pypocketfft.c2c
        data = (np.arange(24, dtype=np.complex64) * (1 - 2j)).reshape(2, 3, 4)
        expected = scipy.fft.ifft2(scipy.fft.fft2(data, norm="ortho") * 1j, norm="ortho")
        work = data.copy()
        forward = c2c(work, _AXES, True, _ORTHO, work, 1)
        work *= 1j
        inverse = c2c(work, _AXES, False, _ORTHO, work, 1)
        if forward is work and inverse is work and np.allclose(work, expected, atol=1e-4):
            return c2c
    except (ImportError, AttributeError, TypeError, ValueError, RuntimeError):
        pass
    return None


_C2C = _checked_binding()


def default_workers() -> int:
    """Threads for batched FFTs: every core this process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)


def fft2(
    a: np.ndarray,
    *,
    s: Sequence[int] | None = None,
    axes: Sequence[int] = _AXES,
    norm: Norm = "ortho",
    workers: int = 1,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Forward FFT over ``axes`` (default the last two; zero frequency at index 0), zero-padded
    to ``s`` when given."""
    return _into(out, scipy.fft.fft2(a, s=s, axes=axes, norm=norm, workers=workers))


def ifft2(
    a: np.ndarray,
    *,
    s: Sequence[int] | None = None,
    axes: Sequence[int] = _AXES,
    norm: Norm = "ortho",
    workers: int = 1,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Inverse FFT over ``axes`` (default the last two), the inverse of :func:`fft2` with the same
    ``norm``."""
    return _into(out, scipy.fft.ifft2(a, s=s, axes=axes, norm=norm, workers=workers))


def _into(out: np.ndarray | None, result: np.ndarray) -> np.ndarray:
    """``result``, or ``out`` with ``result`` written into it."""
    if out is None:
        return result
    out[...] = result
    return out


def dctn(a: np.ndarray, *, axes: Sequence[int] = _AXES) -> np.ndarray:
    """Orthonormal type-II discrete cosine transform over ``axes``: the spectrum of ``a``
    mirrored at its edges (no wrap-around jump)."""
    return scipy.fft.dctn(a, type=2, norm="ortho", axes=axes)


def idctn(a: np.ndarray, *, axes: Sequence[int] = _AXES) -> np.ndarray:
    """The inverse of :func:`dctn`."""
    return scipy.fft.idctn(a, type=2, norm="ortho", axes=axes)


def fft2_inplace(a: np.ndarray, *, forward: bool, workers: int = 1) -> None:
    """Orthonormal 2D FFT (``forward``) or inverse of the last two axes of the complex array
    ``a`` (any strides), written into ``a``: the engine's per-window transform."""
    if _C2C is not None:
        _C2C(a, _AXES, forward, _ORTHO, a, workers)
        return
    transform = scipy.fft.fft2 if forward else scipy.fft.ifft2
    out = transform(a, norm="ortho", overwrite_x=True, workers=workers)
    if out is not a and not np.may_share_memory(out, a):  # scipy made a new array: copy back
        a[...] = out


def fft2_xp(a: Any, *, forward: bool, workers: int = 1) -> Any:
    """Orthonormal 2D FFT (``forward``) or inverse of the last two axes of a complex NumPy or
    CuPy array, the device-aware batched transform of the simultaneous engine.

    Returns the result: ``a`` itself for NumPy (:func:`fft2_inplace`); for CuPy (any other
    array type) the result of ``cupyx.scipy.fft``, which may reuse ``a``'s memory
    (``overwrite_x``), so ``a`` is not to be read afterwards. ``workers`` applies to NumPy.
    """
    if isinstance(a, np.ndarray):
        fft2_inplace(a, forward=forward, workers=workers)
        return a
    device_fft = importlib.import_module("cupyx.scipy.fft")
    transform = device_fft.fft2 if forward else device_fft.ifft2
    return transform(a, axes=_AXES, norm="ortho", overwrite_x=True)


def fftfreq(n: int, d: float = 1.0) -> np.ndarray:
    """Sample frequencies of an ``n``-point transform, in cycles per unit of ``d`` (zero first,
    then positive, then negative: the order every transform here uses)."""
    return np.fft.fftfreq(n, d=d)


def fftshift(a: np.ndarray, axes: int | tuple[int, ...] = (-2, -1)) -> np.ndarray:
    """``a`` with the zero frequency moved from index 0 to the centre of ``axes`` (for display
    and for detector frames, which store it there)."""
    return np.fft.fftshift(a, axes=axes)


def ifftshift(a: np.ndarray, axes: int | tuple[int, ...] = (-2, -1)) -> np.ndarray:
    """The inverse of :func:`fftshift`: the centre of ``axes`` moved to index 0."""
    return np.fft.ifftshift(a, axes=axes)


def fftfreq_grid(shape: tuple[int, int], spacing: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Spatial frequencies ``(ky, kx)`` (cycles per unit of ``spacing``), broadcastable 2D."""
    ky = fftfreq(shape[0], d=spacing)[:, None]
    kx = fftfreq(shape[1], d=spacing)[None, :]
    return ky, kx
