"""The engine's state between iterations: object, probe, positions and the object grid.

Arrays follow :mod:`icgd_core.conventions`. The state is a frozen dataclass whose arrays are
read-only views, so nothing downstream can change a state in place by accident: derive a new
one with :func:`dataclasses.replace`.
"""

import dataclasses
from dataclasses import dataclass

import numpy as np

from icgd_core.config import DataConfig, ExperimentConfig, Geometry
from icgd_core.physics import make_probe

from .grid import HALO_PX, object_grid, windows

__all__ = ["EngineState", "ensure_margin", "initial_object", "initial_state"]


def _read_only(a: np.ndarray) -> np.ndarray:
    view = a.view()
    view.flags.writeable = False
    return view


@dataclass(frozen=True)
class EngineState:
    """Object, probe and positions of a reconstruction.

    ``object``: complex ``(H, W)``, pixel ``(iy, ix)`` at ``object_origin_A + (iy, ix) *
    pixel_size_A``. ``probe``: complex ``(K, K)`` in real space, centred at pixel ``(K//2,
    K//2)``. ``positions_A``: float64 ``(N, 2)`` (y, x) in Å. ``object_origin_A``: float64
    ``(2,)`` (y, x) in Å. ``pixel_size_A``: the reconstruction pixel in Å.
    """

    object: np.ndarray
    probe: np.ndarray
    positions_A: np.ndarray
    object_origin_A: np.ndarray
    pixel_size_A: float

    def __post_init__(self) -> None:
        obj = np.asarray(self.object)
        probe = np.asarray(self.probe)
        if obj.ndim != 2 or not np.iscomplexobj(obj):
            raise ValueError(
                f"EngineState.object: need a complex 2D array, got {obj.dtype} {obj.shape}"
            )
        if probe.ndim != 2 or probe.shape[0] != probe.shape[1] or not np.iscomplexobj(probe):
            raise ValueError(
                f"EngineState.probe: need a complex square (K, K) array, got "
                f"{probe.dtype} {probe.shape}"
            )
        if obj.shape[0] < probe.shape[0] or obj.shape[1] < probe.shape[1]:
            raise ValueError(
                f"EngineState.object: {obj.shape} is smaller than the {probe.shape} probe window"
            )
        positions = np.asarray(self.positions_A, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != 2 or not np.all(np.isfinite(positions)):
            raise ValueError(
                "EngineState.positions_A: need a finite float (N, 2) array of (y, x) in Å, got "
                f"shape {positions.shape}"
            )
        origin = np.asarray(self.object_origin_A, dtype=np.float64)
        if origin.shape != (2,) or not np.all(np.isfinite(origin)):
            raise ValueError(
                f"EngineState.object_origin_A: need a finite (y, x) pair in Å, got {origin!r}"
            )
        pixel = float(self.pixel_size_A)
        if not (np.isfinite(pixel) and pixel > 0):
            raise ValueError(f"EngineState.pixel_size_A: need a positive length in Å, got {pixel}")
        object.__setattr__(self, "object", _read_only(obj))
        object.__setattr__(self, "probe", _read_only(probe))
        object.__setattr__(self, "positions_A", _read_only(positions))
        object.__setattr__(self, "object_origin_A", _read_only(origin))
        object.__setattr__(self, "pixel_size_A", pixel)

    @property
    def window_px(self) -> int:
        """``K``: the probe window's side in pixels."""
        return int(self.probe.shape[0])

    @property
    def n_positions(self) -> int:
        """Number of scan positions ``N``."""
        return int(self.positions_A.shape[0])


_SUM_PATTERNS = 256
"""Patterns summed at a time by :func:`initial_state` (no full-size clamped copy)."""


def _pattern_sums(patterns: np.ndarray) -> np.ndarray:
    """Per-pattern totals ``(N,)`` float64 of the intensities with negative values as zero,
    a block of patterns at a time: the same sums as one whole-stack expression."""
    sums = np.empty(patterns.shape[0], np.float64)
    for first in range(0, patterns.shape[0], _SUM_PATTERNS):
        block = np.maximum(patterns[first : first + _SUM_PATTERNS], 0)
        sums[first : first + _SUM_PATTERNS] = np.sum(block, axis=(1, 2), dtype=np.float64)
    return sums


def initial_object(shape: tuple[int, int], dtype=np.complex64) -> np.ndarray:
    """The starting object: unit transmission everywhere (DESIGN.md §4.6)."""
    return np.ones(shape, dtype=dtype)


def initial_state(
    patterns: np.ndarray,
    positions_A: np.ndarray,
    geometry: Geometry,
    experiment: ExperimentConfig,
    data: DataConfig,
    *,
    margin_px: int | None = None,
) -> EngineState:
    """The starting state: probe from physics, object of ones, grid sized from the positions.

    ``patterns``: intensities ``(N, K, K)``; the probe carries their mean sum (Parseval, with the
    orthonormal FFT). The detector pixel is ``experiment``'s times ``data.detector_bin``.
    ``geometry`` (:func:`icgd_core.config.check_geometry` of the run's config, ``engine.upsample``
    resolved): the probe window is its ``window_px`` pixels of its ``pixel_size_A``, the same Δk
    as the detector's, the probe's aperture unchanged. ``margin_px`` (default ``8 + 10 %`` of
    the scan's extent) leaves room for positions to move.
    """
    patterns = np.asarray(patterns)
    if patterns.ndim != 3 or patterns.shape[1] != patterns.shape[2]:
        raise ValueError(f"patterns: need a (N, K, K) stack, got shape {patterns.shape}")
    positions = np.asarray(positions_A, dtype=np.float64)
    if positions.shape != (patterns.shape[0], 2):
        raise ValueError(
            f"positions_A: need ({patterns.shape[0]}, 2) positions for {patterns.shape[0]} "
            f"patterns, got {positions.shape}"
        )
    if geometry.detector_px != patterns.shape[1]:
        raise ValueError(
            f"geometry: made for a {geometry.detector_px}-px detector, the patterns have "
            f"{patterns.shape[1]} px"
        )
    k, pixel_size_A = geometry.window_px, geometry.pixel_size_A
    if margin_px is None:
        extent_px = float(np.max(np.ptp(positions, axis=0))) / pixel_size_A
        margin_px = 8 + int(np.ceil(0.1 * extent_px))
    grid = object_grid(positions, pixel_size_A, k, margin_px)
    mean_sum = float(np.mean(_pattern_sums(patterns)))
    probe = make_probe(
        k,
        experiment.energy_eV,
        experiment.semiangle_mrad,
        experiment.pixel_invA * data.detector_bin,
        experiment.aberrations_full(),
        total_intensity=mean_sum,
    )
    return EngineState(
        object=initial_object(grid.shape),
        probe=probe,
        positions_A=positions,
        object_origin_A=grid.origin_A,
        pixel_size_A=pixel_size_A,
    )


def ensure_margin(state: EngineState, margin_px: int) -> EngineState:
    """``state``, or a copy whose object is padded with ones so that every window, its halo and
    ``margin_px`` more pixels fit on the grid (for positions that moved towards an edge).

    Padding before the first row or column moves ``object_origin_A`` back accordingly, so every
    object pixel keeps its position in Å.
    """
    if margin_px < 0:
        raise ValueError(f"margin_px: need ≥ 0 pixels, got {margin_px}")
    k = state.window_px
    starts = windows(state.positions_A, state.object_origin_A, state.pixel_size_A, k).starts
    before = np.maximum(0, margin_px + HALO_PX - starts.min(axis=0))
    after = np.maximum(0, starts.max(axis=0) + k + HALO_PX + margin_px - state.object.shape)
    if not (before.any() or after.any()):
        return state
    padded = np.pad(state.object, ((before[0], after[0]), (before[1], after[1])),
                    constant_values=1)
    return dataclasses.replace(
        state,
        object=padded,
        object_origin_A=state.object_origin_A - before * state.pixel_size_A,
    )
