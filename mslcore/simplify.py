"""Isotropic simplification: bring a cloud to near-uniform spacing, never upsampling.

The paper runs an isotropic simplification [30] before the 6-NN Laplace graph, so that the first
ring holds about six points everywhere. We use greedy Poisson-disk elimination (blue noise): points
are visited in a seeded random order and one is kept when no kept point lies closer than the
spacing ``r``; ``r`` is tuned until the kept count is near the target. Every input point keeps its
representative (its nearest kept point), so labels and normals computed on the kept points map back
to the whole cloud.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange
from scipy.spatial import cKDTree

from mslcore.bounds import bounding_extent, bounds
from mslcore.errors import as_points

__all__ = ["Simplification", "simplify"]

# Random sequential adsorption of disks with minimum distance r jams at about 0.70 / r^2 points
# per unit area; from a finite input the greedy pass stops short of that, near 0.57 / r^2.
_PACKING = 0.57
_TOLERANCE = 0.10  # aim for the target count within +-10 %
_MAX_PASSES = 8
_AREA_SAMPLE = 50_000
_AREA_K = 8


class Simplification(NamedTuple):
    """What ``simplify`` answers.

    indices : (m,) int64 sorted indices of the kept input points.
    representative : (n,) int64; for every input point, the position (0..m-1) in ``indices`` of
        its representative, the nearest kept point (a kept point represents itself).
    spacing : the Poisson-disk spacing used (0.0 when nothing was removed).
    """

    indices: np.ndarray
    representative: np.ndarray
    spacing: float


def simplify(
    points: np.ndarray,
    *,
    target_points: int | None = 100_000,
    spacing: float | None = None,
    seed: int = 0,
) -> Simplification:
    """Thin a cloud to near-uniform spacing (greedy Poisson-disk elimination).

    Parameters
    ----------
    points : (n, 3) float
        Input coordinates.
    target_points : int or None
        Wanted number of kept points (reached within about 10 %). A cloud with at most this many
        points is kept whole (identity). ``None`` with no ``spacing`` also keeps all points.
    spacing : float or None
        Use this minimum distance between kept points instead of tuning one for
        ``target_points``.
    seed : int
        Seed of the random visiting order; the same seed gives the same result.

    Returns
    -------
    Simplification
        ``indices`` (m,) int64 sorted, ``representative`` (n,) int64 into ``indices``, ``spacing``.
        Never more points than the input: ``m <= n`` (and fewer than the target when the cloud
        has fewer well separated positions, e.g. coincident points).
    """
    points = as_points(points)
    if target_points is not None:
        if int(target_points) != target_points or target_points < 16:
            raise ValueError(f"target_points must be an integer >= 16, got {target_points!r}")
        target_points = int(target_points)
    if spacing is not None and not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a positive finite number, got {spacing!r}")

    n = len(points)
    if spacing is None and (target_points is None or n <= target_points):
        return _identity(n)

    order = np.random.default_rng(seed).permutation(n).astype(np.int64)
    lo = bounds(points)[0]
    table = _Table(n)
    if spacing is not None:
        extent = float(bounding_extent(points).max())
        radius = max(float(spacing), extent * 1e-9)
        kept = _poisson_disk(points, order, radius, lo, *table.reset())
    else:
        radius, kept = _tune_radius(points, order, lo, table, target_points)

    indices = np.flatnonzero(kept).astype(np.int64)
    if len(indices) == n:
        return _identity(n)
    nearest = _nearest_kept(points, kept, radius, lo, *table.arrays)
    if (nearest < 0).any():  # cannot happen for a maximal sample; kept as a safety net
        missing = np.flatnonzero(nearest < 0)
        _, found = cKDTree(points[indices]).query(points[missing], workers=-1)
        nearest[missing] = indices[found]
    position = np.cumsum(kept, dtype=np.int64) - 1
    return Simplification(indices, position[nearest], radius)


def _identity(n: int) -> Simplification:
    every = np.arange(n, dtype=np.int64)
    return Simplification(every, every.copy(), 0.0)


def _tune_radius(
    points: np.ndarray, order: np.ndarray, lo: np.ndarray, table: _Table, target: int
) -> tuple[float, np.ndarray]:
    """Search the spacing whose Poisson-disk sample has about ``target`` points.

    The count falls roughly as r^-2 on a surface; the exponent is re-estimated (secant in log-log)
    from the passes made, which also copes with regions sparser than r, where all points stay.
    """
    extent = float(bounding_extent(points).max())
    floor = extent * 1e-9 if extent > 0 else 1.0  # keeps grid cells within int64
    radius = max(float(np.sqrt(_PACKING * _surface_area(points, order) / target)), floor)
    slope = -2.0
    previous: tuple[float, int] | None = None
    best: tuple[float, float, np.ndarray] | None = None
    for _ in range(_MAX_PASSES):
        kept = _poisson_disk(points, order, radius, lo, *table.reset())
        count = max(int(kept.sum()), 1)
        error = abs(np.log(count / target))
        if best is None or error < best[0]:
            best = (error, radius, kept)
        if abs(count - target) <= _TOLERANCE * target:
            break
        if previous is not None and previous[1] != count and previous[0] != radius:
            slope = np.log(count / previous[1]) / np.log(radius / previous[0])
            slope = float(np.clip(slope, -3.0, -0.5))
        previous = (radius, count)
        radius = max(radius * float(np.exp(np.log(target / count) / slope)), floor)
        if radius == previous[0]:
            break
    assert best is not None
    if best[2] is not kept:
        # the hash grid holds the last pass: rebuild it for the best one
        kept = _poisson_disk(points, order, best[1], lo, *table.reset())
    return float(best[1]), kept


def _surface_area(points: np.ndarray, order: np.ndarray) -> float:
    """Rough surface area from a random subsample: its size times its mean k-NN area pi d_k^2 / k."""
    sample = points[order[: min(len(points), _AREA_SAMPLE)]]
    k = min(_AREA_K, len(sample) - 1)
    distances, _ = cKDTree(sample).query(sample, k=k + 1, workers=-1)
    area = np.pi * distances[:, -1] ** 2 / k
    mean = float(area.mean())
    if not mean > 0.0:  # duplicates everywhere: fall back on the bounding box
        extent = bounding_extent(points)
        mean = max(float(extent @ extent), 1e-300) / len(sample)
    return mean * len(sample)


class _Table:
    """Open-addressing hash grid reused across passes: cell keys, list heads, per-point links."""

    def __init__(self, n: int) -> None:
        size = 1 << int(np.ceil(np.log2(max(2 * n, 16))))
        self.keys = np.empty((size, 3), dtype=np.int64)
        self.head = np.empty(size, dtype=np.int64)
        self.link = np.empty(n, dtype=np.int64)

    def reset(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self.keys.fill(-1)
        self.head.fill(-1)
        return self.arrays

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.keys, self.head, self.link


@njit(cache=True, inline="always")
def _slot(keys, ix, iy, iz):
    """The slot of cell (ix, iy, iz), or the empty slot where it would go."""
    mask = len(keys) - 1
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)
    s = h & mask
    while keys[s, 0] != -1:
        if keys[s, 0] == ix and keys[s, 1] == iy and keys[s, 2] == iz:
            return s
        s = (s + 1) & mask
    return s


@njit(cache=True, inline="always")
def _cell(points, i, lo, inverse):
    """Point ``i``'s coordinates and its grid cell (cubes of side ``1 / inverse`` from ``lo``)."""
    x, y, z = points[i, 0], points[i, 1], points[i, 2]
    ix = np.int64((x - lo[0]) * inverse)
    iy = np.int64((y - lo[1]) * inverse)
    iz = np.int64((z - lo[2]) * inverse)
    return x, y, z, ix, iy, iz


@njit(cache=True, inline="always")
def _first(keys, head, ix, iy, iz):
    """The first kept point in cell (ix, iy, iz) (its chain goes on through ``link``), -1 if
    the cell holds none."""
    s = _slot(keys, ix, iy, iz)
    return head[s] if keys[s, 0] != -1 else -1


@njit(cache=True, inline="always")
def _distance2(points, q, x, y, z):
    """The squared distance from point ``q`` to (x, y, z)."""
    ex = points[q, 0] - x
    ey = points[q, 1] - y
    ez = points[q, 2] - z
    return ex * ex + ey * ey + ez * ez


@njit(cache=True)
def _poisson_disk(points, order, radius, lo, keys, head, link):
    """Greedy Poisson-disk elimination in ``order``; fills the hash grid of the kept points."""
    n = len(points)
    inverse = 1.0 / radius
    r2 = radius * radius
    kept = np.zeros(n, dtype=np.bool_)
    for t in range(n):
        i = order[t]
        x, y, z, ix, iy, iz = _cell(points, i, lo, inverse)
        free = True
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    q = _first(keys, head, ix + dx, iy + dy, iz + dz)
                    while q != -1:
                        if _distance2(points, q, x, y, z) < r2:
                            free = False
                            break
                        q = link[q]
                    if not free:
                        break
                if not free:
                    break
            if not free:
                break
        if free:
            kept[i] = True
            s = _slot(keys, ix, iy, iz)
            if keys[s, 0] == -1:
                keys[s, 0] = ix
                keys[s, 1] = iy
                keys[s, 2] = iz
            link[i] = head[s]
            head[s] = i
    return kept


@njit(cache=True, parallel=True)
def _nearest_kept(points, kept, radius, lo, keys, head, link):
    """For every point, the input index of its nearest kept point (-1 if none within radius)."""
    n = len(points)
    inverse = 1.0 / radius
    nearest = np.empty(n, dtype=np.int64)
    for i in prange(n):
        if kept[i]:
            nearest[i] = i
            continue
        x, y, z, ix, iy, iz = _cell(points, i, lo, inverse)
        best = -1
        best_d2 = np.inf
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    q = _first(keys, head, ix + dx, iy + dy, iz + dz)
                    while q != -1:
                        d2 = _distance2(points, q, x, y, z)
                        if d2 < best_d2 or (d2 == best_d2 and q < best):
                            best_d2 = d2
                            best = q
                        q = link[q]
        nearest[i] = best
    return nearest
