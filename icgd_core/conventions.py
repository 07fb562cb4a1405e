"""The project's one statement of units, axes and layouts.

- Lengths in Å, angles in mrad, energies in eV; names carry units where ambiguous.
- Datacube axes are ``(scan_y, scan_x, det_y, det_x)``. The scan is row-major: the flat index of
  scan point ``(iy, ix)`` is ``n = iy * Nx + ix``; x (axis 1) is the fast scan direction and a
  "row" is a fixed ``iy``.
- Positions are float64 arrays ``(N, 2)`` of ``(y, x)`` in Å, in the order of the datacube's scan
  axes.
- Detectors record diffraction patterns with zero frequency at pixel ``(K // 2, K // 2)``
  (fftshifted layout). The loader ifftshifts once, so the engine works in numpy's FFT layout
  (zero frequency at pixel ``(0, 0)``).
- Real-space pixel of the reconstruction: ``dx = λ / (K Δθ)`` with the detector pixel ``Δθ`` in
  rad, or ``dx = 1 / (K Δk)`` with ``Δk`` in 1/Å. The probe window is ``K × K`` pixels.
- Object pixel ``(iy, ix)`` sits at ``object_origin_A + (iy, ix) * pixel_size_A`` (Å, (y, x)).
  The probe window of a position ``r`` (Å) covers object pixels ``floor(c) - K//2 + [0, K)``
  per axis with ``c = (r - object_origin_A) / pixel_size_A``; the probe, centred at window
  pixel ``K // 2``, carries the sub-pixel remainder ``c - floor(c)`` as a Fourier phase ramp.
- Bulk arrays are complex64 / float32; positions and fits are float64.
"""

import numpy as np

__all__ = ["COMPLEX", "POSITION", "REAL"]

COMPLEX = np.complex64
REAL = np.float32
POSITION = np.float64
