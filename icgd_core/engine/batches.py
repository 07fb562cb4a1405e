"""Group positions into batches whose object windows do not overlap.

Within such a batch the ePIE object update of every position reads and writes pixels no other
member touches, so updating the batch at once equals updating its members one after another.

Method: cut the plane into square cells of ``ceil(S / m)`` pixels (``S`` the separation) and
colour each cell by its indices modulo ``m + 1`` per axis. Two different cells of one colour
are at least ``m + 1`` cells apart along some axis, so their windows are at least ``S`` pixels
apart there. A batch is "the k-th member of every cell of one colour" (members in random order).
``m`` is chosen per call to give the fewest batches; everything is vectorised, so regrouping
after positions move costs O(N) per candidate ``m``.
"""

import numpy as np

__all__ = ["make_batches", "windows_disjoint"]

_MAX_CELLS_PER_SEPARATION = 32


def _grouping(starts: np.ndarray, separation: int, m: int):
    """(cell id, colour) of each position for ``m`` cells per separation."""
    cell = -(-separation // m)
    c = (starts - starts.min(axis=0)) // cell
    ncx = int(c[:, 1].max()) + 1
    cell_id = c[:, 0] * ncx + c[:, 1]
    colour = (c[:, 0] % (m + 1)) * (m + 1) + (c[:, 1] % (m + 1))
    return cell_id, colour


def _n_batches(cell_id: np.ndarray, colour: np.ndarray) -> int:
    """Batches that a grouping yields: per colour, the largest occupancy of its cells."""
    cells, first, counts = np.unique(cell_id, return_index=True, return_counts=True)
    del cells
    most = np.zeros(int(colour.max()) + 1, dtype=np.int64)
    np.maximum.at(most, colour[first], counts)
    return int(most.sum())


def make_batches(
    starts: np.ndarray,
    separation_px: int,
    rng: np.random.Generator,
    *,
    max_batch: int | None = None,
) -> tuple[np.ndarray, ...]:
    """Partition positions into batches of windows at least ``separation_px`` apart.

    ``starts``: integer window starts ``(N, 2)`` in object pixels. Two windows conflict when
    they are closer than ``separation_px`` along both axes. Returns index arrays (int64) in
    the order to process them: which member of a cell goes to which batch, and the batch
    order, are drawn from ``rng``. ``max_batch`` splits larger batches.
    """
    starts = np.asarray(starts, dtype=np.int64)
    n = starts.shape[0]
    if n == 0:
        return ()
    if separation_px < 1:
        raise ValueError(f"separation_px: need ≥ 1 pixel, got {separation_px}")
    if max_batch is not None and max_batch < 1:
        raise ValueError(f"max_batch: need ≥ 1 or None, got {max_batch}")
    if np.all(np.ptp(starts, axis=0) < separation_px):
        # Every window overlaps every other: one position per batch.
        return tuple(rng.permutation(n)[:, None])
    best = None
    for m in range(1, min(separation_px, _MAX_CELLS_PER_SEPARATION) + 1):
        cell_id, colour = _grouping(starts, separation_px, m)
        count = _n_batches(cell_id, colour)
        if best is None or count < best[0]:
            best = (count, cell_id, colour)
    assert best is not None  # the loop ran at least once: separation_px ≥ 1
    _, cell_id, colour = best
    order = np.lexsort((rng.random(n), cell_id))
    sorted_cells = cell_id[order]
    first = np.ones(n, dtype=bool)
    first[1:] = sorted_cells[1:] != sorted_cells[:-1]
    rank = np.arange(n) - np.maximum.accumulate(np.where(first, np.arange(n), 0))
    n_colours = int(colour.max()) + 1
    key = rank * n_colours + colour[order]
    by_key = np.argsort(key, kind="stable")
    members = order[by_key]
    sorted_key = key[by_key]
    cuts = np.flatnonzero(sorted_key[1:] != sorted_key[:-1]) + 1
    groups = np.split(members, cuts)
    if max_batch is not None:
        groups = [g[i : i + max_batch] for g in groups for i in range(0, g.size, max_batch)]
    return tuple(groups[i] for i in rng.permutation(len(groups)))


def windows_disjoint(starts: np.ndarray, separation_px: int) -> bool:
    """Whether every pair of windows is at least ``separation_px`` apart along some axis."""
    s = np.asarray(starts, dtype=np.int64)
    d = np.abs(s[:, None, :] - s[None, :, :])
    close = np.all(d < separation_px, axis=2)
    np.fill_diagonal(close, False)
    return not bool(np.any(close))
