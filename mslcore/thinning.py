"""A preview of a cloud far larger than it, made in a working set bounded by the tile size.

A preview (``DetectConfig.target_points``, or a cloud too noisy for its density,
``mslcore.noise``) outlier-tests and simplifies the points it is given, about 200 bytes a point:
a 100M-point noisy scan seen as 40,000 points would need 20 GB for it. So the outliers of a
cloud more than THIN_RATIO times its preview's size are tested tile by tile
(``pipeline``), and the other points thinned by cubes (``thin_by_cubes``: one point per occupied
cube, read BLOCK_ROWS rows at a time) to a copy of about COPY_RATIO times the preview; the
preview is made of that copy, and every point of the cloud takes the answer of its nearest kept
point (``spread_nearest``, a block at a time). The copy's points are drawn by a hash of their
coordinates, so a cloud gives the same copy in any order. Sixteen candidates per kept point
leave the simplification's choice about as even as from the whole cloud (BENCHMARKS.md "A
preview made of a copy by cubes": four cost noisy parts up to 0.05 of their tolerant F1).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from mslcore.bounds import bounds
from mslcore.config import PREVIEW_THIN_RATIO
from mslcore.features import rough_spacing

__all__ = [
    "BLOCK_ROWS",
    "COPY_RATIO",
    "THIN_RATIO",
    "preview_copy",
    "spread_nearest",
    "thin_by_cubes",
]

THIN_RATIO = PREVIEW_THIN_RATIO  # a preview of a cloud more than this many times its size
COPY_RATIO = 16  # the copy: about this many times the preview's points
BLOCK_ROWS = 1 << 20  # rows read at a time
_TRIES = 4  # passes over the cloud at most, to bring the copy within half and twice COPY_RATIO
_FIRST_SLOTS = 1 << 16  # the cube table's first size (it doubles when half full)
_EMPTY = -1
_MAX_CELL = 2.0**62  # a cube index past this (a stray at an absurd distance) is clipped to it


def preview_copy(
    points: np.ndarray,
    target_points: int,
    *,
    seed: int = 0,
    leave_out: np.ndarray | None = None,
) -> np.ndarray:
    """The rows of the copy of ``points`` (n, 3), more than THIN_RATIO x ``target_points``
    points, that a preview of ``target_points`` points is made of: (m,) int64 sorted, m about
    COPY_RATIO x ``target_points`` (within half and twice that where the cloud allows),
    one point per cube of a side chosen from the cloud's spacing (``features.rough_spacing``)
    and corrected from the count found, at most four passes. ``leave_out``: (n,) bool, rows
    never kept (the cloud's outliers: kept by cubes, strays would weigh as much as the
    surface)."""
    n = len(points)
    wanted = COPY_RATIO * target_points
    side = rough_spacing(points, seed=seed) * np.sqrt(n / wanted)
    for _ in range(_TRIES):
        rows = thin_by_cubes(points, side=side, seed=seed, leave_out=leave_out)
        fits = COPY_RATIO // 2 * target_points <= len(rows) <= THIN_RATIO * target_points
        if fits or len(rows) == 0:
            break
        side *= np.sqrt(len(rows) / wanted)  # a surface's cubes: as many as 1 / side^2
    return rows


def thin_by_cubes(
    points: np.ndarray, *, side: float, seed: int = 0, leave_out: np.ndarray | None = None
) -> np.ndarray:
    """One point of ``points`` (n, 3) per occupied cube of edge ``side`` (cubes counted from
    the cloud's lower corner): the point of the cube whose coordinates hash lowest (with
    ``seed``), so the same points in any order give the same points kept. ``leave_out``: (n,)
    bool, rows never kept. Returns the rows kept, (m,) int64 sorted. Reads BLOCK_ROWS rows at a
    time into a table of the cubes met."""
    if not side > 0:
        raise ValueError(f"side must be > 0, got {side!r}")
    lower, _ = bounds(points)
    table = _CubeTable()
    for start in range(0, len(points), BLOCK_ROWS):
        rows = np.arange(start, min(start + BLOCK_ROWS, len(points)))
        if leave_out is not None:
            rows = rows[~leave_out[rows]]
        block = np.asarray(points[rows])
        cells = np.minimum(np.floor((block - lower) / side), _MAX_CELL).astype(np.int64)
        table.add(cells, _coordinate_hash(block, seed), rows)
    return table.rows()


def spread_nearest(
    points: np.ndarray, copy: np.ndarray, values: list[np.ndarray]
) -> list[np.ndarray]:
    """Each of ``values`` (arrays of the m points ``copy`` (m, 3), along their first axis) for
    every point of ``points`` (n, 3): its nearest copy point's (a copy point is its own
    nearest). Queried BLOCK_ROWS points at a time."""
    tree = cKDTree(np.asarray(copy, dtype=np.float64))
    out = [np.empty((len(points), *v.shape[1:]), dtype=v.dtype) for v in values]
    for start in range(0, len(points), BLOCK_ROWS):
        block = np.asarray(points[start : start + BLOCK_ROWS], dtype=np.float64)
        nearest = tree.query(block, k=1, workers=-1)[1]
        for spread, value in zip(out, values):
            spread[start : start + len(block)] = value[nearest]
    return out


def _coordinate_hash(block: np.ndarray, seed: int) -> np.ndarray:
    """(b,) uint64: a well-mixed hash of each point's coordinate bits and ``seed``."""
    wide = np.ascontiguousarray(block, dtype=np.float64).view(np.uint64)
    mixed = np.full(len(block), (int(seed) * 0x9E3779B97F4A7C15) % 2**64, np.uint64)
    for axis in range(3):
        mixed = _mix(mixed ^ wide[:, axis])
    return mixed


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser (uint64 arithmetic wraps, as the hash wants)."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


class _CubeTable:
    """An open-addressing table of the cubes met: each cube's cell, lowest hash and its row."""

    def __init__(self) -> None:
        self._allocate(_FIRST_SLOTS)
        self.used = 0

    def _allocate(self, slots: int) -> None:
        self.cells = np.zeros((slots, 3), dtype=np.int64)
        self.hashes = np.zeros(slots, dtype=np.uint64)
        self.slot_rows = np.full(slots, _EMPTY, dtype=np.int64)

    def add(self, cells: np.ndarray, hashes: np.ndarray, rows: np.ndarray) -> None:
        """The points of one block: ``cells`` (b, 3), ``hashes`` (b,), ``rows`` (b,)."""
        done = 0
        while done < len(cells):
            done, self.used = _insert(
                cells, hashes, rows, done, self.cells, self.hashes, self.slot_rows, self.used
            )
            if done < len(cells):  # half full: twice the slots, the cubes met inserted again
                held = self.slot_rows != _EMPTY
                cells_held, hashes_held, rows_held = (
                    self.cells[held],
                    self.hashes[held],
                    self.slot_rows[held],
                )
                self._allocate(2 * len(self.slot_rows))
                self.used = _reinsert(
                    cells_held, hashes_held, rows_held, self.cells, self.hashes, self.slot_rows
                )

    def rows(self) -> np.ndarray:
        return np.sort(self.slot_rows[self.slot_rows != _EMPTY])


@njit(cache=True, inline="always")
def _slot_of(cx, cy, cz, mask):
    h = (
        np.uint64(cx) * np.uint64(0x9E3779B97F4A7C15)
        ^ np.uint64(cy) * np.uint64(0xC2B2AE3D27D4EB4F)
        ^ np.uint64(cz) * np.uint64(0x165667B19E3779F9)
    )
    h ^= h >> np.uint64(29)
    return np.int64(h & np.uint64(mask))


@njit(cache=True)
def _insert(cells, hashes, rows, start, table_cells, table_hashes, table_rows, used):
    """Insert points ``start``..; stops before the table passes half full. Returns (the next
    point to insert, the slots used)."""
    slots = len(table_rows)
    mask = slots - 1
    for i in range(start, len(cells)):
        if 2 * (used + 1) > slots:
            return i, used
        cx, cy, cz = cells[i, 0], cells[i, 1], cells[i, 2]
        s = _slot_of(cx, cy, cz, mask)
        while True:
            if table_rows[s] == -1:
                table_cells[s, 0], table_cells[s, 1], table_cells[s, 2] = cx, cy, cz
                table_hashes[s], table_rows[s] = hashes[i], rows[i]
                used += 1
                break
            if table_cells[s, 0] == cx and table_cells[s, 1] == cy and table_cells[s, 2] == cz:
                if hashes[i] < table_hashes[s]:
                    table_hashes[s], table_rows[s] = hashes[i], rows[i]
                break
            s = (s + 1) & mask
    return len(cells), used


@njit(cache=True)
def _reinsert(cells, hashes, rows, table_cells, table_hashes, table_rows):
    """Put the distinct cubes ``cells`` back into an empty, larger table; returns the count."""
    mask = len(table_rows) - 1
    for i in range(len(cells)):
        s = _slot_of(cells[i, 0], cells[i, 1], cells[i, 2], mask)
        while table_rows[s] != -1:
            s = (s + 1) & mask
        table_cells[s] = cells[i]
        table_hashes[s], table_rows[s] = hashes[i], rows[i]
    return len(cells)
