"""Preallocated work arrays of the ePIE pass (:mod:`.epie`), reused between passes."""

import numpy as np

from .grid import HALO_PX

__all__ = ["Workspace"]


class Workspace:
    """Preallocated work arrays for batches of up to ``capacity`` windows, and fixed views of
    them for one-position batches.

    ``modulus`` and ``residual`` hold the detector's ``detector × detector`` frequencies. When
    the window is larger (upsampling), ``factor`` is the window-sized modulus factor, zero
    outside the detector (only its detector pixels are ever written), and ``window_real`` a
    window-sized real buffer; otherwise both are ``residual`` and ``modulus``.
    """

    def __init__(self, capacity: int, k: int, detector: int, complex_dtype, real_dtype):
        kh = k + 2 * HALO_PX
        shape = (capacity, k, k)
        self.capacity = capacity
        self.halo = np.empty((capacity, kh, kh), complex_dtype)
        self.probe = np.empty(shape, complex_dtype)
        self.wave = np.empty(shape, complex_dtype)
        self.aux = np.empty(shape, complex_dtype)
        self.difference = np.empty((capacity, 2, k, kh), complex_dtype)
        self.gradient = np.empty((capacity, 2, k, k), complex_dtype)
        self.modulus = np.empty((capacity, detector, detector), real_dtype)
        self.residual = np.empty((capacity, detector, detector), real_dtype)
        if detector == k:
            self.factor, self.window_real = self.residual, self.modulus
        else:
            self.factor = np.zeros(shape, real_dtype)
            self.window_real = np.empty(shape, real_dtype)
        # Central differences on the flattened halo: rows 1..K of the halo, all columns, are
        # one contiguous run, so each difference is a contiguous subtraction whose columns
        # 1..K are the window's (see gradient.py).
        self.halo1 = self.halo[0]
        self.patch1 = self.halo1[HALO_PX:-HALO_PX, HALO_PX:-HALO_PX]
        flat = self.halo1.reshape(-1)
        run = k * kh
        self.differences1 = tuple(
            (flat[kh + step : kh + step + run], flat[kh - step : kh - step + run],
             self.difference[0, axis].reshape(-1))
            for axis, step in enumerate((kh, 1))
        )
        self.difference1 = self.difference[0][:, :, HALO_PX:-HALO_PX]
        self.gradient1 = self.gradient[0]
        self.gradient1_rows = self.gradient[0].reshape(2, k * k).view(real_dtype)
