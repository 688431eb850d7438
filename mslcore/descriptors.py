"""CNC descriptors (Eqs. 6-8): |cos| of normal angles over each neighbourhood, serialised.

Beside the paper's CNC, each neighbour can carry its distance to the centre (in units of the
estimated spacing h), its wavefront level and its height above the centre's tangent plane:
cheap, scale-free channels that tell the network where on the patch each normal sits and how
the patch itself bends.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from mslcore.config import FEATURES
from mslcore.din import Neighbourhood
from mslcore.normals import sym3_eigenvalues


@nb.njit(cache=True, parallel=True)
def _descriptor_kernel(
    points, normals, smooth, indices, levels, unit, by_value, channels, out, offset
):
    n, s = indices.shape
    n_channels = channels.shape[0]
    n_blocks = min(n, 64)
    block = (n + n_blocks - 1) // n_blocks
    for b in nb.prange(n_blocks):
        dist = np.empty(s, dtype=np.float64)
        cnc = np.empty(s, dtype=np.float64)
        height = np.empty(s, dtype=np.float64)
        cnc_smooth = np.empty(s, dtype=np.float64)
        sorted_key = np.empty(s, dtype=np.float64)
        order = np.empty(s, dtype=np.int64)
        for i in range(b * block, min(n, (b + 1) * block)):
            p = offset + i  # the centre point of row i
            for t in range(s):
                j = indices[i, t]
                dx = points[j, 0] - points[p, 0]
                dy = points[j, 1] - points[p, 1]
                dz = points[j, 2] - points[p, 2]
                dist[t] = np.sqrt(dx * dx + dy * dy + dz * dz) / unit
                height[t] = abs(dx * normals[p, 0] + dy * normals[p, 1] + dz * normals[p, 2]) / unit
                c = normals[p, 0] * normals[j, 0] + normals[p, 1] * normals[j, 1]
                c += normals[p, 2] * normals[j, 2]
                cnc[t] = min(abs(c), 1.0)
                c = (
                    smooth[p, 0] * smooth[j, 0]
                    + smooth[p, 1] * smooth[j, 1]
                    + smooth[p, 2] * smooth[j, 2]
                )
                cnc_smooth[t] = min(abs(c), 1.0)
                key = -cnc[t] if by_value else dist[t]
                # insertion sort: wavefront order is nearly distance order, so this is ~linear
                q = t
                while q > 0 and sorted_key[q - 1] > key:
                    sorted_key[q] = sorted_key[q - 1]
                    order[q] = order[q - 1]
                    q -= 1
                sorted_key[q] = key
                order[q] = t
            for t in range(s):
                q = order[t]
                for c in range(n_channels):
                    ch = channels[c]
                    if ch == 0:
                        out[i, t, c] = cnc[q]
                    elif ch == 1:
                        out[i, t, c] = dist[q]
                    elif ch == 2:
                        out[i, t, c] = levels[i, q]
                    elif ch == 3:
                        out[i, t, c] = height[q]
                    else:
                        out[i, t, c] = cnc_smooth[q]
    return out


def cnc_descriptors(
    points: np.ndarray,
    normals: np.ndarray,
    neighbourhood: Neighbourhood,
    *,
    unit: float,
    serialization: str = "distance",
    features: tuple[str, ...] = ("cnc",),
    smooth_normals: np.ndarray | None = None,
    out: np.ndarray | None = None,
    rows: slice = slice(None),
) -> np.ndarray:
    """Per-point descriptor over one neighbourhood scale.

    points : (n, 3) float; normals : (n, 3) unit, unoriented; neighbourhood : size s.
    unit : length that distances are divided by (the pipeline's estimated spacing h).
    serialization : "distance" sorts entries by Euclidean distance to the centre (the paper's
        default), "value" by CNC, largest first.
    smooth_normals : (n, 3) unit normals of a larger scale, needed for the "cnc_smooth" channel.
    out : optional (m, s, c) float32 array (a view into a larger matrix is fine) to fill.
    rows : the centre points to describe, a contiguous slice of 0..n (all by default), so a
        large cloud can be described and classified chunk by chunk.
    Returns (n, s, c) float32 with the channels of ``features`` in order.
    """
    if serialization not in ("distance", "value"):
        raise ValueError(f"serialization must be 'distance' or 'value', got {serialization!r}")
    if unit <= 0:
        raise ValueError(f"unit must be positive, got {unit}")
    channels = np.asarray([FEATURES.index(f) for f in features], dtype=np.int64)
    if "cnc_smooth" in features and smooth_normals is None:
        raise ValueError("the 'cnc_smooth' channel needs smooth_normals")
    smooth = normals if smooth_normals is None else smooth_normals
    start, stop, _ = rows.indices(len(neighbourhood.indices))
    n, s = stop - start, neighbourhood.indices.shape[1]
    if out is None:
        out = np.empty((n, s, len(channels)), dtype=np.float32)
    elif out.shape != (n, s, len(channels)) or out.dtype != np.float32:
        raise ValueError(
            f"out must be ({n}, {s}, {len(channels)}) float32, got {out.shape} {out.dtype}"
        )
    _descriptor_kernel(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(normals, dtype=np.float64),
        np.ascontiguousarray(smooth, dtype=np.float64),
        np.ascontiguousarray(neighbourhood.indices[start:stop]),
        np.ascontiguousarray(neighbourhood.levels[start:stop]),
        float(unit),
        serialization == "value",
        channels,
        out,
        start,
    )
    return out


@nb.njit(cache=True, parallel=True)
def _eigen_kernel(points, indices, offset):
    n, s = indices.shape
    out = np.empty((n, 2), dtype=np.float32)
    for i in nb.prange(n):
        p = offset + i
        mx, my, mz = points[p, 0], points[p, 1], points[p, 2]
        for t in range(s):
            j = indices[i, t]
            mx += points[j, 0]
            my += points[j, 1]
            mz += points[j, 2]
        m = s + 1.0
        mx, my, mz = mx / m, my / m, mz / m
        c00 = c01 = c02 = c11 = c12 = c22 = 0.0
        for t in range(s + 1):
            q = np.int64(p) if t == s else np.int64(indices[i, t])
            dx, dy, dz = points[q, 0] - mx, points[q, 1] - my, points[q, 2] - mz
            c00 += dx * dx
            c01 += dx * dy
            c02 += dx * dz
            c11 += dy * dy
            c12 += dy * dz
            c22 += dz * dz
        e0, e1, e2 = sym3_eigenvalues(c00, c01, c02, c11, c12, c22)
        total = max(e0 + e1 + e2, 1e-300)
        out[i, 0] = max(e0, 0.0) / total
        out[i, 1] = max(e1, 0.0) / total
    return out


def neighbourhood_eigenvalues(
    points: np.ndarray, neighbourhood: Neighbourhood, rows: slice = slice(None)
) -> np.ndarray:
    """(λ0, λ1) / (λ0 + λ1 + λ2) of each neighbourhood's covariance (centre included), ascending.

    λ0/Σ is the surface variation (0 on a plane, up to 1/3 at a corner); λ1/Σ tells an edge
    (one spread direction fewer) from a corner. Returns (n, 2) float32.
    """
    return _eigen_kernel(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(neighbourhood.indices[rows]),
        rows.indices(len(neighbourhood.indices))[0],
    )
