"""Exact duplicate points: each location described once, every copy given its answer.

Merged scans and re-exported files often hold a point twice or more (LAStools ships
``lasduplicate`` for it). No neighbourhood the network learned from holds a copy: on a 50k-point
part with every point doubled, F1 fell from 0.941 to 0.115, and with eight copies to 0.000, a
quarter of the points flagged as strays. So ``detect`` describes the distinct points only and
gives every copy its first copy's answer. ``first_rows`` hands the pipeline those distinct
points, as a copy or, for a cloud the caller owns, gathered in place and put back afterwards.
"""

from __future__ import annotations

import mmap
from collections.abc import Iterator
from contextlib import contextmanager
from typing import NamedTuple

import numpy as np

from mslcore.tiles import index_type

__all__ = ["Copies", "find_copies", "first_rows", "point_keys"]

_C1, _C2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def _mix(a: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser, in place on a uint64 array: every input bit moves every output
    bit (the coordinates of generated or scanned clouds share long runs of equal bits)."""
    a ^= a >> np.uint64(30)
    a *= _C1
    a ^= a >> np.uint64(27)
    a *= _C2
    a ^= a >> np.uint64(31)
    return a


_CHUNK = 1 << 20  # rows widened to float64 at a time


def _bits(points: np.ndarray) -> np.ndarray:
    """(n, 3) uint64: the rows' float64 bits (float32 rows widened: the same bits either way)."""
    return np.ascontiguousarray(points, dtype=np.float64).view(np.uint64).reshape(-1, 3)


def _row_hash(points: np.ndarray) -> np.ndarray:
    """(n,) uint64: one 64-bit hash per row of its float64 bits, a million rows at a time (no
    float64 copy of a float32 cloud)."""
    key = np.empty(len(points), dtype=np.uint64)
    with np.errstate(over="ignore"):
        for start in range(0, len(points), _CHUNK):
            rows = _bits(points[start : start + _CHUNK])
            part = _mix(rows[:, 0].copy())
            part = _mix(part ^ rows[:, 1])
            key[start : start + len(rows)] = _mix(part ^ rows[:, 2])
    return key


def point_keys(points: np.ndarray) -> np.ndarray:
    """(n,) int64 non-negative name of each point (n, 3) from its coordinates alone: a 63-bit
    hash of their float64 bits. A point's DIN neighbourhoods are drawn by its key
    (``din.din_neighbourhoods``), so they depend on where the points lie, not on their rows:
    not on the input order, on the tile a point falls in, or on stray points left out around
    it. Distinct points (``find_copies`` runs first) share a key with odds of about n^2 / 2^64
    (one in 3,700 clouds of 100M points); two that do draw alike."""
    return (_row_hash(points) >> np.uint64(1)).view(np.int64)


class Copies(NamedTuple):
    """Which points repeat another.

    firsts : (m,) ascending, the first point (in input order) at each distinct location.
    of : (n,) per point the position in ``firsts`` of its location's first point.

    Both int32 below 2**31 points (``tiles.index_type``): they live as long as the cloud's
    answers, 8 bytes a point then, where a handful of copies (a scan quantized on its file's
    grid holds some) would otherwise cost 16.
    """

    firsts: np.ndarray
    of: np.ndarray


def find_copies(points: np.ndarray) -> Copies | None:
    """The exact copies among ``points`` (n, 3) float (equal rows, as float64 bits), or None
    when every point is distinct.

    One 64-bit hash per row, sorted in place: where no two hashes agree no two rows do (about
    50 ms for 1M points, 9 bytes a point). Where some agree, the rows of equal hashes are
    compared (peak about 24 bytes a point, in int32 rows below 2**31 points); should two
    differ (a collision), ``np.unique`` of the rows decides."""
    key = _row_hash(points)
    key.sort()
    if not (key[1:] == key[:-1]).any():
        return None
    n = len(points)
    rows = index_type(n)
    key = _row_hash(points)  # again: the sorted one has lost the rows
    order = np.argsort(key, kind="stable").astype(rows)  # equal keys keep input order
    key = key[order]
    same = key[1:] == key[:-1]
    del key
    if not (_bits(points[order[1:][same]]) == _bits(points[order[:-1][same]])).all():
        _, first, of = np.unique(_bits(points), axis=0, return_index=True, return_inverse=True)
        first = first[of.ravel()].astype(rows)
    else:
        starts = np.concatenate([[True], ~same])  # the first row of each run of equal rows
        del same
        run = np.cumsum(starts, dtype=rows)
        run -= 1
        first = np.empty(n, dtype=rows)
        first[order] = order[starts][run]  # a run's first row is its least: stable order
        del run, order, starts
    firsts = np.flatnonzero(first == np.arange(n, dtype=rows)).astype(rows)
    if len(firsts) == n:
        return None
    rank = np.empty(n, dtype=rows)  # each first row's place in firsts
    rank[firsts] = np.arange(len(firsts), dtype=rows)
    return Copies(firsts, rank[first])


@contextmanager
def first_rows(
    array: np.ndarray, copies: Copies, *, in_place: bool = False
) -> Iterator[np.ndarray]:
    """The rows ``array[copies.firsts]`` (m, ...), for the length of a ``with`` block.

    array : (n, ...) the cloud's coordinates ``copies`` was found in (``find_copies``).
    in_place : gather the rows into ``array``'s own first m rows rather than a copy, and put
        every row back, bit for bit, when the block ends, whether or not it raised (each row
        that repeats another equals it, so the distinct rows and ``copies.of`` give all of
        them). It saves a copy of the cloud (12 bytes a float32 point) through the whole run,
        for a caller that owns ``array``: no one else may read it meanwhile. An array that is
        read-only, not C-contiguous or backed by a file (a memory map, which would write the
        file) is copied however this is set.
    """
    if not (in_place and _gatherable(array)):
        yield array[copies.firsts]
        return
    m = len(copies.firsts)
    buffer = np.empty((min(_CHUNK, len(array)), *array.shape[1:]), dtype=array.dtype)
    gathered = 0  # rows 0..gathered hold distinct rows 0..gathered
    try:
        for begin in range(0, m, len(buffer)):  # forwards: firsts[i] >= i, read before written
            end = min(begin + len(buffer), m)
            _copy_rows(array, copies.firsts[begin:end], begin, buffer)
            gathered = end
        yield array[:m]
    finally:  # backwards: of[i] <= i, and the rows before a chunk are still distinct ones
        for end in range(len(array) if gathered == m else gathered, 0, -len(buffer)):
            begin = max(0, end - len(buffer))
            _copy_rows(array, copies.of[begin:end], begin, buffer)


def _gatherable(array: np.ndarray) -> bool:
    """Whether ``array`` may be moved about in place: writable, C-contiguous, in memory."""
    if not (array.flags.writeable and array.flags.c_contiguous):
        return False
    base = array
    while base is not None:
        if isinstance(base, (np.memmap, mmap.mmap)):
            return False
        base = getattr(base, "base", None)
    return True


def _copy_rows(array: np.ndarray, source: np.ndarray, begin: int, buffer: np.ndarray) -> None:
    """``array[begin:begin + len(source)] = array[source]`` through ``buffer`` (no allocation)."""
    rows = buffer[: len(source)]
    np.take(array, source, axis=0, out=rows, mode="clip")  # "clip": unbuffered, rows are valid
    array[begin : begin + len(source)] = rows
