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


@nb.njit(cache=True, parallel=True, fastmath=True)
def _descriptor_kernel(
    points, normals, smooth, indices, levels, unit, by_value, channels, out, offset
):
    n, s = indices.shape
    n_channels = channels.shape[0]
    n_blocks = min(n, 64)
    block = (n + n_blocks - 1) // n_blocks
    inv_unit = 1.0 / unit
    for b in nb.prange(n_blocks):
        sorted_key = np.empty(s, dtype=np.float64)
        order = np.empty(s, dtype=np.int64)
        values = np.empty(len(FEATURES), dtype=np.float64)  # one neighbour's channels
        for i in range(b * block, min(n, (b + 1) * block)):
            p = offset + i  # the centre point of row i
            px, py, pz = points[p, 0], points[p, 1], points[p, 2]
            ax, ay, az = normals[p, 0], normals[p, 1], normals[p, 2]
            sx, sy, sz = smooth[p, 0], smooth[p, 1], smooth[p, 2]
            # first the order alone (squared distance, or CNC for "value")...
            for t in range(s):
                j = indices[i, t]
                if by_value:
                    c = ax * normals[j, 0] + ay * normals[j, 1] + az * normals[j, 2]
                    key = -min(abs(c), 1.0)
                else:
                    dx, dy, dz = points[j, 0] - px, points[j, 1] - py, points[j, 2] - pz
                    key = dx * dx + dy * dy + dz * dz
                # insertion sort: wavefront order is nearly distance order, so this is ~linear
                q = t
                while q > 0 and sorted_key[q - 1] > key:
                    sorted_key[q] = sorted_key[q - 1]
                    order[q] = order[q - 1]
                    q -= 1
                sorted_key[q] = key
                order[q] = t
            # ...then every channel, written straight into its serialised slot
            for t in range(s):
                q = order[t]
                j = indices[i, q]
                dx, dy, dz = points[j, 0] - px, points[j, 1] - py, points[j, 2] - pz
                c = ax * normals[j, 0] + ay * normals[j, 1] + az * normals[j, 2]
                values[0] = min(abs(c), 1.0)
                values[1] = np.sqrt(dx * dx + dy * dy + dz * dz) * inv_unit
                values[2] = levels[i, q]
                values[3] = abs(dx * ax + dy * ay + dz * az) * inv_unit
                c = sx * smooth[j, 0] + sy * smooth[j, 1] + sz * smooth[j, 2]
                values[4] = min(abs(c), 1.0)
                for k in range(n_channels):
                    out[i, t, k] = values[channels[k]]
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
