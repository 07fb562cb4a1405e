"""Preallocated work arrays of the ePIE pass (:mod:`.epie`), reused between passes."""

import numpy as np
from numpy.lib.stride_tricks import as_strided

from .grid import HALO_PX

__all__ = ["Workspace"]


class Workspace:
    """Preallocated work arrays for batches of up to ``capacity`` windows, and fixed views of
    them for one-position batches (the names ending in ``1``).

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
        self.probe1, self.wave1, self.aux1 = self.probe[0], self.wave[0], self.aux[0]
        self.modulus1, self.residual1 = self.modulus[0], self.residual[0]
        self.factor1, self.window_real1 = self.factor[0], self.window_real[0]
        self.halo1 = self.halo[0]
        self.halo_window1 = self.halo1[HALO_PX:-HALO_PX, HALO_PX:-HALO_PX]
        self._central_differences(k, kh)
        self.gradient1 = self.gradient[0]
        rows = self.gradient[0].reshape(2, k * k).view(real_dtype)  # (re, im) per axis
        self.gradient1_rows = rows
        self.gradient1_lhs, self.gradient1_rhs = rows[:, None, :], rows[:, :, None]
        self.wave1_floats = self.wave1.reshape(-1).view(real_dtype)
        # One position's contiguous object patch and 2D Fourier ramp: window-sized arrays of
        # their own (a batch of one leaves the rest of the batch buffers unused).
        self.patch1 = np.empty((k, k), complex_dtype)
        self.ramp1 = np.empty((k, k), complex_dtype)

    def _central_differences(self, k: int, kh: int) -> None:
        """Views for both central differences of ``halo1`` in one subtraction.

        On the flattened halo, rows 1..K (all columns) are one contiguous run of ``K (K+2)``
        pixels; the difference along y subtracts the runs one row below and above it, along x
        one pixel right and left. ``ahead1`` and ``behind1`` stack those runs ``(2, K (K+2))``
        (y, x) as strided views, so ``ahead1 − behind1`` written to ``difference1_rows`` gives
        both differences, whose columns 1..K are the window's (``difference1``; see
        gradient.py).
        """
        flat = self.halo1.reshape(-1)
        run = k * kh
        item = flat.itemsize
        # Rows (y, x) of ahead start at pixels 2 kh and kh + 1, of behind at 0 and kh − 1.
        self.ahead1 = as_strided(flat[2 * kh :], shape=(2, run),
                                 strides=(-(kh - 1) * item, item), writeable=False)
        self.behind1 = as_strided(flat, shape=(2, run), strides=((kh - 1) * item, item),
                                  writeable=False)
        self.difference1_rows = self.difference[0].reshape(2, run)
        self.difference1 = self.difference[0][:, :, HALO_PX:-HALO_PX]
