"""The array-module dispatch: NumPy on the CPU, CuPy on a CUDA device, one code for both.

An :class:`ArrayModule` names the module (``xp``) that the simultaneous kernel
(:mod:`._simultaneous`) computes with and moves arrays between host and device. Its FFTs go
through :func:`icgd_core.fft.fft2_xp` (pocketfft in place for NumPy, ``cupyx.scipy.fft`` for
CuPy). CuPy is imported only when ``engine.device = "gpu"`` asks for it (the ``gpu`` extra,
``pip install 'icgd[gpu]'``); without it, or without a CUDA device, :func:`array_module`
refuses with a :class:`~icgd_core.config.ConfigError` naming ``engine.device``.
"""

import importlib
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from icgd_core.config import ConfigError, Device
from icgd_core.fft import fft2_xp

__all__ = ["GPU_EXTRA", "ArrayModule", "array_module", "gpu_unavailable_reason"]

GPU_EXTRA = "pip install 'icgd[gpu]'"
"""How to install CuPy for CUDA 12 with this package (the ``gpu`` extra: ``cupy-cuda12x``)."""


def _import_cupy() -> tuple[ModuleType | None, str | None]:
    """(cupy, none) when CuPy imports and sees a CUDA device, else (none, why not)."""
    try:
        cupy = importlib.import_module("cupy")
    except ImportError as error:
        return None, f"CuPy is not installed ({error})"
    except OSError as error:  # a CuPy build whose CUDA libraries are missing
        return None, f"CuPy does not load ({error})"
    try:
        count = int(cupy.cuda.runtime.getDeviceCount())
    except (cupy.cuda.runtime.CUDARuntimeError, RuntimeError, OSError) as error:
        return None, f"CuPy finds no usable CUDA driver or device ({error})"
    if count < 1:
        return None, "CuPy is installed but this machine has no CUDA device"
    return cupy, None


def gpu_unavailable_reason() -> str | None:
    """Why ``engine.device = "gpu"`` cannot run here, or none when it can."""
    return _import_cupy()[1]


@dataclass(frozen=True)
class ArrayModule:
    """The array module ``xp`` of one device, with its transfers and FFTs.

    ``name``: ``"numpy"`` or ``"cupy"``. Arrays made by ``xp`` live on the device; the
    engine's state (:class:`~icgd_core.engine.EngineState`) always holds host (NumPy) arrays.
    """

    name: str
    xp: Any

    @property
    def on_host(self) -> bool:
        """Whether ``xp`` is NumPy (arrays in host memory)."""
        return self.name == "numpy"

    def to_device(self, a: np.ndarray, dtype: Any = None, *, copy: bool = False) -> Any:
        """``a`` as a C-contiguous ``xp`` array of ``dtype`` (a copy on a device; on the host
        ``a`` itself when it already fits, unless ``copy``)."""
        if copy:
            return self.xp.array(a, dtype=dtype, order="C", copy=True)
        return self.xp.ascontiguousarray(self.xp.asarray(a, dtype=dtype))

    def to_host(self, a: Any) -> np.ndarray:
        """``a`` as a NumPy array (copied from the device; on the host, ``a`` itself)."""
        if self.on_host:
            return np.asarray(a)
        return np.asarray(self.xp.asnumpy(a))

    def fft2(self, a: Any, *, forward: bool, workers: int = 1) -> Any:
        """Orthonormal 2D FFT (``forward``) or inverse over the last two axes of the complex
        ``a``; returns the result, ``a`` itself where the transform runs in place."""
        return fft2_xp(a, forward=forward, workers=workers)

    def synchronize(self) -> None:
        """Wait for the device's queued work (for timing); nothing on the host."""
        if not self.on_host:
            self.xp.cuda.get_current_stream().synchronize()


def array_module(device: Device) -> ArrayModule:
    """The :class:`ArrayModule` of ``device``; ``gpu`` without CuPy or a CUDA device raises
    :class:`~icgd_core.config.ConfigError` naming ``engine.device`` and the fix."""
    if device is Device.CPU:
        return ArrayModule("numpy", np)
    elif device is Device.GPU:
        cupy, reason = _import_cupy()
        if cupy is None:
            raise ConfigError(
                f"engine.device = 'gpu' cannot run here: {reason}. The GPU engine needs CuPy "
                f"for CUDA 12 (the gpu extra: {GPU_EXTRA}) and a CUDA device; or set "
                "engine.device to 'cpu'",
                field="engine.device",
            )
        return ArrayModule("cupy", cupy)
    else:
        raise ConfigError(f"engine.device: unknown device {device!r}", field="engine.device")
