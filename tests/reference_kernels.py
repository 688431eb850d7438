"""The descriptor kernels as first written (one pass per quantity, insertion-sorted rows):
the reference the fused kernel of ``mslcore.descriptors`` is checked against, value for value,
and timed against (``bench/kernels.py``)."""

from __future__ import annotations

import numba as nb
import numpy as np

from mslcore.config import FEATURES
from mslcore.edgefit import edge_fit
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


def reference_describe(features, rows: slice, normal_sets: np.ndarray | None = None) -> np.ndarray:
    """``Features.describe`` as computed before the fused kernel: per scale the CNC kernel,
    the eigenvalue kernel and ``edge_fit`` on (normals, smooth normals), each its own pass."""
    start, stop, _ = rows.indices(len(features.order))
    config, n = features.config, stop - start
    n_channels = len(config.features)
    channels = np.asarray([FEATURES.index(f) for f in config.features], dtype=np.int64)
    smooth = features.normals if features.smooth_normals is None else features.smooth_normals
    if normal_sets is None:  # the old pipeline kept this stack for all chunks
        normal_sets = np.stack([features.normals, smooth]).astype(np.float64)
    out = np.empty((n, features.width), dtype=np.float32)
    column = 0
    for s, hood in zip(config.scales, features.neighbourhoods):
        block = out[:, column : column + s * n_channels].reshape(n, s, n_channels)
        _descriptor_kernel(
            features.points,
            features.normals,
            np.ascontiguousarray(smooth, dtype=np.float64),
            np.ascontiguousarray(hood.indices[start:stop]),
            np.ascontiguousarray(hood.levels[start:stop]),
            float(features.unit),
            config.serialization == "value",
            channels,
            block,
            start,
        )
        column += s * n_channels
        if config.eigenvalues:
            out[:, column : column + 2] = _eigen_kernel(
                features.points, np.ascontiguousarray(hood.indices[start:stop]), start
            )
            column += 2
        if config.edge_fit:
            out[:, column : column + 6] = edge_fit(
                features.points, normal_sets, hood, unit=features.unit, rows=slice(start, stop)
            )
            column += 6
        if config.roughness:
            out[:, column] = features.roughness
            column += 1
    return out
