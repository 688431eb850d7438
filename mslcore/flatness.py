"""Points the network need not see: those whose largest neighbourhood is a flat, full disc.

Far from every edge, a point's largest DIN neighbourhood lies on one plane: its smooth normals
agree with the centre's, its points sit on the centre's tangent plane, and they surround the
centre. The network gives such points almost nothing (at most 0.15 on generated validation
parts of every condition, 0.22 on their scans; its threshold is 0.475: BENCHMARKS.md, "Flat
points skip the network"), and on large smooth clouds they are many of the points (a third of
a 100k-point CAD part, three fifths of a 1M one), so ``detect`` leaves them out of the
descriptors and the network and gives them probability 0 (``DetectConfig.skip_flat``).

All three tests are needed. Normals and heights alone pass a point at the border of a hole or
of a scan's occluded face, where one face of an edge was never seen; the offset of the
neighbourhood's centroid tells that border (on validation scans, the border points the network
called sharp lay 1.6-2.5 h from their neighbourhood's centroid; the median point inside a
surface lies 0.5 h from it). Each test reads the point's own neighbourhood only, so a tile
decides exactly as the whole cloud would.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from mslcore.din import Neighbourhood

FLAT_COS = 0.004  # mean 1 - |cos| between the centre's and its neighbours' smooth normals (~5 deg)
FLAT_HEIGHT = 0.2  # RMS height of the neighbours above the centre's tangent plane, in h
FLAT_OFFSET = 0.7  # distance from the centre to its neighbourhood's centroid, in h


def flat_rows(data: np.ndarray, neighbourhood: Neighbourhood, *, unit: float, n_rows: int):
    """(n_rows,) bool: which of the first ``n_rows`` rows are flat (module docstring).

    data : (n, 9) float64 ``descriptors.neighbour_data(points, normals, smooth_normals)``.
    neighbourhood : the largest scale's (at least ``n_rows`` rows).
    unit : the spacing unit h.
    """
    if unit <= 0:
        raise ValueError(f"unit must be positive, got {unit}")
    if data.ndim != 2 or data.shape[1] < 9:
        raise ValueError(f"data must be (n, 9) positions, normals, smooth normals: {data.shape}")
    indices = neighbourhood.indices[:n_rows]
    return _flat_kernel(data, indices, unit, FLAT_COS, FLAT_HEIGHT, FLAT_OFFSET)


@nb.njit(cache=True, parallel=True, fastmath=True)
def _flat_kernel(data, indices, unit, max_cos, max_height, max_offset):
    n, s = indices.shape
    out = np.zeros(n, dtype=np.bool_)
    for i in nb.prange(n):
        nx, ny, nz = data[i, 3], data[i, 4], data[i, 5]
        sx, sy, sz = data[i, 6], data[i, 7], data[i, 8]
        bend = height = gx = gy = gz = 0.0
        for t in range(s):
            j = indices[i, t]
            dx, dy, dz = data[j, 0] - data[i, 0], data[j, 1] - data[i, 1], data[j, 2] - data[i, 2]
            bend += 1.0 - abs(sx * data[j, 6] + sy * data[j, 7] + sz * data[j, 8])
            d = dx * nx + dy * ny + dz * nz
            height += d * d
            gx += dx
            gy += dy
            gz += dz
        offset = np.sqrt(gx * gx + gy * gy + gz * gz) / s
        out[i] = (
            bend / s < max_cos
            and np.sqrt(height / s) < max_height * unit
            and offset < max_offset * unit
        )
    return out
