"""Spatial tiles of a large cloud: a k-d split by point count, and each tile's halo.

A cloud too large to describe in one go is cut into boxes holding at most ``tile_points``
points each (split at the median of the longest side, so boxes stay compact in 3-D: scans are
not 2.5-D). Every point lies in exactly one box, its tile's *core*; a tile is described with
the points of every other box within ``halo`` of its own (its *halo*), so that each core point
sees the neighbourhood it would see in the whole cloud. The plan and a tile's region are pure
functions of the coordinates, so any process can rebuild tile ``t`` alone.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mslcore.bounds import bounds

__all__ = ["TileCells", "TilePlan", "index_type", "plan_tiles", "refine_tiles", "tile_region"]


class TilePlan(NamedTuple):
    """The tiles of a cloud.

    order : (n,) int32 (int64 past 2**31 points) permutation of the points: tile t's core is
        ``order[starts[t]:starts[t+1]]`` (in increasing point index). Half the bytes of int64:
        a plan and its cells hold two such arrays for the whole cloud while the tiles run.
    starts : (T + 1,) int64 offsets into ``order``.
    lower, upper : (T, 3) float64 corners of each tile's box; the boxes partition the cloud's
        bounding box, and a core point lies in its box (the upper side is closed where a point
        sits on a split plane).
    """

    order: np.ndarray
    starts: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    @property
    def n_tiles(self) -> int:
        return len(self.starts) - 1

    def core(self, t: int) -> np.ndarray:
        """(m,) indices of tile ``t``'s own points (``order``'s type), increasing."""
        return self.order[self.starts[t] : self.starts[t + 1]]


def plan_tiles(
    points: np.ndarray, *, tile_points: int, box: tuple[np.ndarray, np.ndarray] | None = None
) -> TilePlan:
    """Split a cloud into boxes of at most ``tile_points`` points: a k-d split of each box
    into the fewest tiles its points need, ceil(n / tile_points), shared out between its two
    halves (the cut at the median when the count is even), so the tiles are about equal and
    as large as allowed (fewer halo points than halving down to a power of two).

    Parameters
    ----------
    points : (n, 3) float
    tile_points : int
        Most core points per tile, at least 1. A cloud of at most this many points is one tile.
    box : (lower, upper), optional
        The box to split (default: the points' bounding box). Splits cut a box's longest side,
        so a tile planned in its own box splits as the whole cloud's plan would go on splitting it.

    Returns
    -------
    TilePlan
        Tiles in k-d order (neighbouring tiles tend to be close in the list).
    """
    if int(tile_points) != tile_points or tile_points < 1:
        raise ValueError(f"tile_points must be a positive integer, got {tile_points!r}")
    points = np.asarray(points)  # float32 stays float32
    n = len(points)
    if box is None:
        lo, hi = bounds(points)
    else:
        lo, hi = (np.array(side, dtype=np.float64) for side in box)
    pending = [(np.arange(n, dtype=index_type(n)), lo, hi)]
    tiles: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    while pending:
        index, box_lo, box_hi = pending.pop()
        if len(index) <= tile_points:
            tiles.append((np.sort(index), box_lo, box_hi))
            continue
        axis = int(np.argmax(box_hi - box_lo))
        count = -(-len(index) // tile_points)  # the fewest tiles this box can be cut into
        half = len(index) * (count // 2) // count  # the left part's share of them
        values = points[index, axis]  # compared as they are: widening orders nothing new
        part = np.argpartition(values, half)
        cut = float(values[part[half]])
        left, right = index[part[:half]], index[part[half:]]
        del index, values, part  # before the next split takes as much again
        left_hi, right_lo = box_hi.copy(), box_lo.copy()
        left_hi[axis], right_lo[axis] = cut, cut
        pending.append((right, right_lo, box_hi))  # popped second: left first, k-d order
        pending.append((left, box_lo, left_hi))
    sizes = np.array([len(t[0]) for t in tiles], dtype=np.int64)
    return TilePlan(
        order=np.concatenate([t[0] for t in tiles]),
        starts=np.concatenate([[0], np.cumsum(sizes)]),
        lower=np.array([t[1] for t in tiles], dtype=np.float64),
        upper=np.array([t[2] for t in tiles], dtype=np.float64),
    )


class TileCells(NamedTuple):
    """Each tile's core cut finer (``refine_tiles``): ``cells`` is a ``TilePlan`` of k-d cells
    (each inside one tile's core), tile t's cells are ``first[t] .. first[t + 1] - 1``."""

    cells: TilePlan
    first: np.ndarray


def refine_tiles(points: np.ndarray, plan: TilePlan, *, cell_points: int) -> TileCells:
    """Cut every tile of ``plan`` into k-d cells of at most ``cell_points`` points
    (``plan_tiles`` of its core in its box: the cells a plan of the whole cloud at
    ``cell_points`` finds, up to points tied at a median), so that ``tile_region`` scans only
    the cells near a tile's box, not all its neighbours' points (read in random order on a
    large cloud, those reads cost more than the comparisons)."""
    orders, starts, lowers, uppers, first = [], [np.zeros(1, np.int64)], [], [], [0]
    offset = 0
    for t in range(plan.n_tiles):
        core = plan.core(t)
        box = (plan.lower[t], plan.upper[t])
        sub = plan_tiles(points[core], tile_points=cell_points, box=box)
        orders.append(core[sub.order])
        starts.append(offset + sub.starts[1:])
        lowers.append(sub.lower)
        uppers.append(sub.upper)
        offset += len(core)
        first.append(first[-1] + sub.n_tiles)
    cells = TilePlan(
        np.concatenate(orders), np.concatenate(starts), np.vstack(lowers), np.vstack(uppers)
    )
    return TileCells(cells, np.asarray(first, dtype=np.int64))


def tile_region(
    points: np.ndarray, plan: TilePlan, t: int, halo: float, *, cells: TileCells | None = None
) -> np.ndarray:
    """Indices of tile ``t``'s core, then of its halo: the other tiles' points within ``halo``
    of its box (per axis: the box grown by ``halo`` on every side), found through the plan's
    boxes, so only the tiles near it are looked at (with ``cells``, ``refine_tiles`` of the
    plan: only the cells near it; the same answer).

    Returns (m,) indices (the plan's ``order`` type): the ``len(plan.core(t))`` core indices
    first, then the halo's, each increasing.
    """
    lo, hi = plan.lower[t] - halo, plan.upper[t] + halo
    boxes = plan if cells is None else cells.cells
    near = np.flatnonzero(np.all((boxes.upper >= lo) & (boxes.lower <= hi), axis=1))
    if cells is None:
        near = near[near != t]
    else:
        near = near[(near < cells.first[t]) | (near >= cells.first[t + 1])]
    parts = []
    for u in near:
        index = boxes.core(int(u))
        cell = points[index]
        inside = (cell[:, 0] >= lo[0]) & (cell[:, 0] <= hi[0])  # axis by axis: numpy's
        for axis in (1, 2):  # reduction of an (m, 3) array along its rows is slow
            inside &= (cell[:, axis] >= lo[axis]) & (cell[:, axis] <= hi[axis])
        parts.append(index[inside])
    core = plan.core(t)
    around = np.sort(np.concatenate(parts)) if parts else core[:0]
    return np.concatenate([core, around])


def index_type(n: int) -> type:
    """The integer type of indices into ``n`` rows: int32 where it holds them, else int64."""
    return np.int32 if n < 2**31 else np.int64


HALO_GROWTH = 1.15  # a halo found too narrow is regrown to this times the reach it lacked


def halo_needed(core: np.ndarray, reach: np.ndarray, tiles: TilePlan, t: int) -> float:
    """The narrowest halo around tile ``t``'s box that holds every core point's ball of
    dependence: the largest distance by which a ball (centre ``core`` (m, 3) in input
    coordinates, radius ``reach`` (m,), e.g. ``features.core_reach``) crosses a face of the
    box, each face's need capped where the grown box already passes the cloud's bounding box
    (nothing lies beyond). A point deep inside its tile may reach far without widening the
    halo; no balls need no halo."""
    if len(core) == 0:
        return 0.0
    lower, upper = tiles.lower[t], tiles.upper[t]
    radius = reach.astype(np.float64)[:, None] * (1 + 1e-6)  # reach is float32, rounded
    below = np.minimum(bounds(radius - (core - lower))[1], lower - tiles.lower.min(axis=0))
    above = np.minimum(bounds(radius - (upper - core))[1], tiles.upper.max(axis=0) - upper)
    return float(max(0.0, below.max(), above.max()))
