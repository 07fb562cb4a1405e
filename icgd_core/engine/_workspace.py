"""Preallocated work arrays of the ePIE pass (:mod:`.epie`), reused between passes."""

import numpy as np

__all__ = ["Workspace"]


class Workspace:
    """Preallocated work arrays for batches of up to ``capacity`` windows, and fixed views of
    them for one-position batches (the names ending in ``1``).

    ``probe`` (shifted probes), ``wave`` (exit waves, their spectra and ``χ``) and ``aux`` (the
    probe updates) are window-sized complex. When the window is larger than the detector
    (upsampling), ``factor`` is the window-sized modulus factor, zero outside the detector
    (only its detector pixels are ever written); otherwise the factor is applied where it is
    computed and ``factor`` is one unused pixel per window.
    """

    def __init__(self, capacity: int, k: int, detector: int, complex_dtype, real_dtype):
        shape = (capacity, k, k)
        self.capacity = capacity
        self.probe = np.empty(shape, complex_dtype)
        self.wave = np.empty(shape, complex_dtype)
        self.aux = np.empty(shape, complex_dtype)
        self.factor = np.zeros(shape if detector != k else (capacity, 1, 1), real_dtype)
        self.probe1, self.wave1, self.aux1 = self.probe[0], self.wave[0], self.aux[0]
        self.factor1 = self.factor[0]
