"""Species and bonds of fitted columns: the two sublattices of the bond graph by amplitude,
and the bond lengths and angles between the two species of a pair (MoS2: Mo–S2 at ``a/√3``,
S2–Mo–S2 angles of 120°)."""

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from icgd_core.analysis._checks import check_labels, check_positions

__all__ = ["BondStatistics", "bond_statistics", "classify_species"]


@dataclass(frozen=True)
class BondStatistics:
    """Bonds from columns of ``pair[0]`` to columns of ``pair[1]``."""

    pair: tuple[str, str]
    distances_A: np.ndarray
    """float64 ``(K,)`` bond lengths, Å."""
    bonds: np.ndarray
    """int ``(K, 2)`` indices ``(centre, neighbour)`` into the positions."""
    angles_deg: np.ndarray
    """float64 ``(L,)`` angles between every two bonds of one centre column, degrees."""
    distance_mean_A: float
    distance_std_A: float
    angle_mean_deg: float
    angle_std_deg: float



def _two_means(amplitudes: np.ndarray) -> np.ndarray:
    """True for the bright cluster of the exact 1D 2-means split (least within-cluster SS)."""
    order = np.argsort(amplitudes, kind="stable")
    a = amplitudes[order]
    n = a.size
    k = np.arange(1, n)  # size of the dim cluster
    s1 = np.cumsum(a)[:-1]
    s2 = np.cumsum(a**2)[:-1]
    total, total2 = a.sum(), np.sum(a**2)
    within = (s2 - s1**2 / k) + ((total2 - s2) - (total - s1) ** 2 / (n - k))
    split = int(np.argmin(within)) + 1
    bright = np.zeros(n, dtype=bool)
    bright[order[split:]] = True
    return bright


def _sublattices(positions: np.ndarray, max_bond_A: float) -> list[tuple[np.ndarray, ...]]:
    """Two-colour each connected component of the bond graph (bonds ≤ ``max_bond_A``).

    Returns one ``(side_a, side_b)`` pair of index arrays per bipartite component and a
    one-tuple of all its indices for a component with an odd cycle.
    """
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    adjacent = (distance <= max_bond_A) & ~np.eye(len(positions), dtype=bool)
    colour = np.full(len(positions), -1)
    components: list[tuple[np.ndarray, ...]] = []
    for seed in range(len(positions)):
        if colour[seed] >= 0:
            continue
        colour[seed] = 0
        queue: list[int] = [seed]
        members: list[int] = [seed]
        bipartite = True
        while queue:
            i = queue.pop()
            for j in np.flatnonzero(adjacent[i]):
                if colour[j] < 0:
                    colour[j] = 1 - colour[i]
                    queue.append(int(j))
                    members.append(int(j))
                elif colour[j] == colour[i]:
                    bipartite = False
        found = np.array(members)
        if bipartite:
            components.append((found[colour[found] == 0], found[colour[found] == 1]))
        else:
            components.append((found,))
    return components


def classify_species(
    amplitudes_rad: np.ndarray,
    labels: tuple[str, str],
    *,
    positions_A: np.ndarray | None = None,
    max_bond_A: float | None = None,
) -> np.ndarray:
    """Split columns into two species by peak amplitude; the brighter get ``labels[0]``.

    Without positions each column is classified alone (exact 1D 2-means of the amplitudes).
    With ``positions_A`` and ``max_bond_A`` the bonds between the two species form a
    bipartite graph (the MoS2 honeycomb): each connected part is split into its two
    sublattices and the sublattice of higher mean amplitude gets ``labels[0]``. This holds
    where single columns differ too little to split (multislice phases of Mo and S2 are within
    ~10 % of each other); a part with an odd cycle, or a lone column, falls back to 2-means.
    """
    amplitudes = np.asarray(amplitudes_rad, dtype=np.float64)
    if amplitudes.ndim != 1 or amplitudes.size < 2 or not np.all(np.isfinite(amplitudes)):
        raise ValueError(f"amplitudes_rad must be ≥ 2 finite values, got shape "
                         f"{amplitudes.shape}: drop flagged columns (ok false) first")
    bright = _two_means(amplitudes)
    if positions_A is not None:
        positions = check_positions(positions_A, "positions_A")
        if positions.shape[0] != amplitudes.size:
            raise ValueError(f"positions_A must have one row per amplitude "
                             f"({amplitudes.size}), got {positions.shape[0]}")
        if max_bond_A is None or not (math.isfinite(max_bond_A) and max_bond_A > 0):
            raise ValueError(f"max_bond_A must be a finite length > 0 Å with positions_A, "
                             f"got {max_bond_A}")
        for sides in _sublattices(positions, max_bond_A):
            if len(sides) == 2 and len(sides[0]) and len(sides[1]):
                a_brighter = amplitudes[sides[0]].mean() >= amplitudes[sides[1]].mean()
                bright[sides[0]] = a_brighter
                bright[sides[1]] = not a_brighter
    out = np.empty(amplitudes.size, dtype=np.asarray(labels).dtype)
    out[bright] = labels[0]
    out[~bright] = labels[1]
    return out


def bond_statistics(
    positions_A: npt.ArrayLike,
    labels: npt.ArrayLike,
    *,
    pair: tuple[str, str] = ("Mo", "S2"),
    max_distance_A: float,
) -> BondStatistics:
    """Bond lengths (Å) from every ``pair[0]`` column to the ``pair[1]`` columns within
    ``max_distance_A``, and the angles (degrees) between every two bonds of one centre."""
    positions = check_positions(positions_A, "positions_A")
    labels = check_labels(labels, len(positions))
    if not (math.isfinite(max_distance_A) and max_distance_A > 0):
        raise ValueError(f"max_distance_A must be a finite length > 0 Å, got {max_distance_A}")
    centres = np.flatnonzero(labels == pair[0])
    partners = np.flatnonzero(labels == pair[1])
    distances: list[float] = []
    bonds: list[tuple[int, int]] = []
    angles: list[float] = []
    for c in centres:
        vectors = positions[partners] - positions[c]
        length = np.hypot(vectors[:, 0], vectors[:, 1])
        near = length <= max_distance_A
        distances.extend(length[near])
        bonds.extend((int(c), int(p)) for p in partners[near])
        unit = vectors[near] / length[near, None]
        for i in range(len(unit)):
            for j in range(i + 1, len(unit)):
                cosine = np.clip(unit[i] @ unit[j], -1.0, 1.0)
                angles.append(math.degrees(math.acos(cosine)))
    if not distances:
        raise ValueError(f"no {pair[0]}–{pair[1]} bond shorter than max_distance_A "
                         f"({max_distance_A} Å): check the labels or raise max_distance_A")
    lengths = np.asarray(distances)
    between = np.asarray(angles, dtype=np.float64)
    return BondStatistics(
        pair=(pair[0], pair[1]),
        distances_A=lengths,
        bonds=np.asarray(bonds, dtype=np.int64).reshape(-1, 2),
        angles_deg=between,
        distance_mean_A=float(lengths.mean()),
        distance_std_A=float(lengths.std()),
        angle_mean_deg=float(between.mean()) if between.size else math.nan,
        angle_std_deg=float(between.std()) if between.size else math.nan,
    )
