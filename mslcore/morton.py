"""Morton (Z-order) order of a cloud: nearby points get nearby indices, so that graph walks,
k-NN queries and gathers read memory in runs instead of at random.

``spatial_order`` is deterministic and exact whatever the thread count: each point's code is
a function of its own coordinates and the cloud's grid box, and ties keep input order (a stable
order, found by sorting each code packed with its index, which is ~3 times faster than a
stable ``argsort`` of the codes).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from mslcore.bounds import bounds

__all__ = ["spatial_order"]

MORTON_BITS = 10  # bits per axis: a grid of 1024^3 cells over the box's longest side
_INDEX_BITS = 64 - 3 * MORTON_BITS  # the packed sort holds indices below 2^34
#: the grid spans the box of the points between these quantiles of each axis (from an even
#: sample of at most _SAMPLE points) when the whole box is more than FAR_SPAN times longer:
#: two stray points 16,000 units off a unit part put the whole part in one cell, so the order
#: was the input order, and the k-NN, normals and rings read memory at random (the rings 4
#: to 9 times slower, the run 2 to 3 times: BENCHMARKS.md "A far stray and the spatial
#: order"); points outside take the nearest cell
FAR_QUANTILES = (0.01, 0.99)
FAR_SPAN = 8.0
_SAMPLE = 65_536
#: a cell holding more points than this reads as a crowded grid (two parts 1,000 times their
#: size apart each fill a cell or two: 2 to 3 times slower), and the order is taken again on a
#: grid of 2**FINE_BITS cells a side with a stable argsort (a 63-bit code leaves no room for the
#: packed sort's index); a part sampled at any density holds a few points a cell
CROWDED_CELL = 4_096
FINE_BITS = 21


def spatial_order(points: np.ndarray) -> np.ndarray:
    """(n,) int64 permutation that sorts the (n, 3) ``points`` by Morton code (ties in input
    order), over a grid of ``2**MORTON_BITS`` cells along the longest side of the points' box
    (of their bulk's, when a few lie far off it: ``FAR_SPAN``), or of ``2**FINE_BITS`` cells
    when that grid is crowded (``CROWDED_CELL``)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    low, span = _grid_box(points)
    code = _morton_codes(points, low, span, MORTON_BITS)
    if n >= 1 << _INDEX_BITS:
        order = np.argsort(code, kind="stable")
        crowded = n > CROWDED_CELL and _largest_run(code[order], np.uint64(0)) > CROWDED_CELL
    else:
        packed = (code << np.uint64(_INDEX_BITS)) | np.arange(n, dtype=np.uint64)
        packed.sort()  # distinct keys: any sort is the stable order of the codes
        order = (packed & np.uint64((1 << _INDEX_BITS) - 1)).astype(np.int64)
        crowded = n > CROWDED_CELL and _largest_run(packed, np.uint64(_INDEX_BITS)) > CROWDED_CELL
    if crowded:
        order = np.argsort(_morton_codes(points, low, span, FINE_BITS), kind="stable")
    return order


@nb.njit(cache=True)
def _largest_run(keys, shift):
    """The most keys in a row that share their code (``key >> shift``), of sorted ``keys``."""
    best, run = 1, 1
    for i in range(1, len(keys)):
        if keys[i] >> shift == keys[i - 1] >> shift:
            run += 1
        else:
            best, run = max(best, run), 1
    return max(best, run)


def _grid_box(points: np.ndarray) -> tuple[np.ndarray, float]:
    """(low corner, longest side) of the box the Morton grid spans: the points' box, or that
    of their bulk when a few points lie far off it (``FAR_QUANTILES``)."""
    low, high = bounds(points)
    span = float((high - low).max())
    if len(points) > 1_000:
        sample = points[:: max(1, len(points) // _SAMPLE)]
        bulk_low, bulk_high = np.quantile(sample, FAR_QUANTILES, axis=0)
        bulk = float((bulk_high - bulk_low).max())
        if bulk > 0 and span > FAR_SPAN * bulk:
            return bulk_low - 0.01 * bulk, 1.02 * bulk
    return low, span if span > 0 else 1.0


@nb.njit(cache=True, parallel=True)
def _morton_codes(points, low, span, bits):
    n = len(points)
    top = (1 << bits) - 1
    code = np.empty(n, dtype=np.uint64)
    for i in nb.prange(n):
        c = np.uint64(0)
        for axis in range(3):
            at = (points[i, axis] - low[axis]) / span * top
            cell = np.uint64(int(min(max(at, 0.0), top)))  # outside the grid: the nearest cell
            for bit in range(bits):
                c |= ((cell >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
        code[i] = c
    return code
