"""CNC descriptors (Eqs. 6-8): |cos| of normal angles over each neighbourhood, serialised.

Beside the paper's CNC, each neighbour can carry its distance to the centre (in units of the
estimated spacing h), its wavefront level and its height above the centre's tangent plane:
cheap, scale-free channels that tell the network where on the patch each normal sits and how
the patch itself bends.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

from mslcore.config import EDGE_FIT_CAP, FEATURES
from mslcore.din import Neighbourhood
from mslcore.edgefit import _fit_patch
from mslcore.normals import sym3_eigenvalues


@nb.njit(cache=True, inline="always")
def _distance_ranks(key, packed, rank, order, low, bits):
    """rank[t] = position of entry t when the keys are sorted stably (ties keep slot order);
    order is its inverse.

    Each key's float64 bits, made order-preserving as an int64, lose their ``bits`` lowest bits
    to the slot index: the packed keys are then distinct and one branch-free count per entry
    ranks them. Where two keys agree in all kept bits (exact or near ties) the packed order may
    not be the keys' own, so those rows fall back to an exact insertion sort.
    """
    s = key.shape[0]
    raw = key.view(np.int64)
    for t in range(s):
        v = raw[t]
        if v < 0:  # negative floats: flip the magnitude bits so the ints order as the floats
            v ^= np.int64(0x7FFFFFFFFFFFFFFF)
        packed[t] = (v & ~low) | t
    for t in range(s):
        kt = packed[t]
        r = 0
        for u in range(s):
            r += packed[u] < kt
        rank[t] = r
    for t in range(s):
        order[rank[t]] = t
    tie = False
    for q in range(1, s):
        tie |= (packed[order[q]] >> bits) == (packed[order[q - 1]] >> bits)
    if tie:
        for t in range(s):  # insertion sort of the slots by key (stable)
            k = key[t]
            q = t
            while q > 0 and key[order[q - 1]] > k:
                order[q] = order[q - 1]
                q -= 1
            order[q] = t
        for q in range(s):
            rank[order[q]] = q


@nb.njit(cache=True, parallel=True, fastmath=True)
def _neighbourhood_kernel(
    data,
    indices,
    levels,
    centres,
    scales,
    layout,
    fit_columns,
    unit,
    cap,
    by_value,
    channels,
    roughness,
    out,
):
    """Every per-neighbourhood quantity of the rows ``centres`` (n,), at every scale, from one
    gather per point.

    data : (N, 3 + 3 k) float64, per point its position then k unit normal sets (set 0: the
        normals, set 1: the smooth normals of the "cnc_smooth" channel).
    indices, levels : (N, S) every row's largest neighbourhood, read at the centres' rows;
        the neighbourhood of size s is its first s entries.
    scales : (k,) the sizes, each at most S; layout : (k, 4) per scale the first column in
        ``out`` of its serialised channels (s len(channels)), eigenvalue ratios (2), two-plane
        fits on the normal sets starting at ``fit_columns`` (3 len(fit_columns)) and the
        cloud's ``roughness`` (1); -1 where the scale has none.
    out : (n, width) float32.
    """
    n, big = centres.shape[0], indices.shape[1]
    width = data.shape[1]
    n_channels, n_fits = channels.shape[0], fit_columns.shape[0]
    do_cnc = False
    for si in range(scales.shape[0]):
        do_cnc |= layout[si, 0] >= 0
    bits = 1
    while (1 << bits) < big:
        bits += 1
    low = np.int64((1 << bits) - 1)
    inv_unit = 1.0 / unit
    n_blocks = min(n, 64)
    block = (n + n_blocks - 1) // n_blocks
    for b in nb.prange(n_blocks):
        # the patch: entries 0 .. S-1 the neighbours, positions relative to the centre, entry S
        # the centre; a smaller scale's patch puts the centre in its entry s while it is read
        g = np.empty((width, big + 1))
        saved = np.empty(width)
        key = np.empty(big)
        packed = np.empty(big, dtype=np.int64)
        rank = np.empty(big, dtype=np.int64)
        order = np.empty(big, dtype=np.int64)
        ch = np.empty((len(FEATURES), big))  # each neighbour's channels, in slot order
        wa = np.empty(big + 1)
        for i in range(b * block, min(n, (b + 1) * block)):
            p = centres[i]
            cx, cy, cz = data[p, 0], data[p, 1], data[p, 2]
            for t in range(big):
                j = indices[p, t]
                g[0, t] = data[j, 0] - cx
                g[1, t] = data[j, 1] - cy
                g[2, t] = data[j, 2] - cz
            if width >= 9:  # the pipeline's layout, unrolled
                for t in range(big):
                    j = indices[p, t]
                    g[3, t], g[4, t], g[5, t] = data[j, 3], data[j, 4], data[j, 5]
                    g[6, t], g[7, t], g[8, t] = data[j, 6], data[j, 7], data[j, 8]
            for c in range(9 if width >= 9 else 3, width):
                for t in range(big):
                    g[c, t] = data[indices[p, t], c]
            g[0, big] = g[1, big] = g[2, big] = 0.0
            for c in range(3, width):
                g[c, big] = data[p, c]
            if do_cnc:
                # one stable order of all S entries serves every scale: a scale's order is its
                # slots' subsequence of it
                ax, ay, az = g[3, big], g[4, big], g[5, big]
                sx, sy, sz = g[6, big], g[7, big], g[8, big]
                for t in range(big):
                    if by_value:
                        c = ax * g[3, t] + ay * g[4, t] + az * g[5, t]
                        key[t] = -min(abs(c), 1.0)
                    else:
                        key[t] = g[0, t] * g[0, t] + g[1, t] * g[1, t] + g[2, t] * g[2, t]
                _distance_ranks(key, packed, rank, order, low, bits)
                for t in range(big):  # every channel in slot order (vectorised)
                    dx, dy, dz = g[0, t], g[1, t], g[2, t]
                    c = ax * g[3, t] + ay * g[4, t] + az * g[5, t]
                    ch[0, t] = min(abs(c), 1.0)
                    ch[1, t] = np.sqrt(dx * dx + dy * dy + dz * dz) * inv_unit
                    ch[2, t] = levels[p, t]
                    ch[3, t] = abs(dx * ax + dy * ay + dz * az) * inv_unit
                    c = sx * g[6, t] + sy * g[7, t] + sz * g[8, t]
                    ch[4, t] = min(abs(c), 1.0)
            for si in range(scales.shape[0]):
                s = scales[si]
                column = layout[si, 0]
                if column >= 0:  # the channels in their serialised slots
                    q = 0
                    for r in range(big):
                        t = order[r]
                        if t < s:
                            for k in range(n_channels):
                                out[i, column + q * n_channels + k] = ch[channels[k], t]
                            q += 1
                if layout[si, 1] < 0 and (layout[si, 2] < 0 or n_fits == 0):
                    if layout[si, 3] >= 0:
                        out[i, layout[si, 3]] = roughness
                    continue
                m = s + 1
                for c in range(width):
                    saved[c] = g[c, s]
                    g[c, s] = g[c, big]
                column = layout[si, 1]
                if column >= 0:
                    mx = my = mz = 0.0
                    for t in range(m):
                        mx += g[0, t]
                        my += g[1, t]
                        mz += g[2, t]
                    mx, my, mz = mx / m, my / m, mz / m
                    c00 = c01 = c02 = c11 = c12 = c22 = 0.0
                    for t in range(m):
                        dx, dy, dz = g[0, t] - mx, g[1, t] - my, g[2, t] - mz
                        c00 += dx * dx
                        c01 += dx * dy
                        c02 += dx * dz
                        c11 += dy * dy
                        c12 += dy * dz
                        c22 += dz * dz
                    e0, e1, e2 = sym3_eigenvalues(c00, c01, c02, c11, c12, c22)
                    total = max(e0 + e1 + e2, 1e-300)
                    out[i, column] = max(e0, 0.0) / total
                    out[i, column + 1] = max(e1, 0.0) / total
                column = layout[si, 2]
                if column >= 0:
                    patch = g[:, :m]
                    for f in range(n_fits):
                        c = fit_columns[f]
                        x, y, z = patch[0], patch[1], patch[2]
                        nx, ny, nz = patch[c], patch[c + 1], patch[c + 2]
                        d, cos, res = _fit_patch(x, y, z, nx, ny, nz, wa[:m], unit, cap)
                        out[i, column + 3 * f] = d
                        out[i, column + 3 * f + 1] = cos
                        out[i, column + 3 * f + 2] = res
                if layout[si, 3] >= 0:
                    out[i, layout[si, 3]] = roughness
                for c in range(width):
                    g[c, s] = saved[c]
    return out


def neighbour_data(points: np.ndarray, *normal_sets: np.ndarray) -> np.ndarray:
    """(n, 3 + 3 k) float64: each point's position and its k normal sets side by side, the
    layout the neighbourhood kernel gathers one row per neighbour from."""
    return np.ascontiguousarray(np.hstack([points, *normal_sets]), dtype=np.float64)


class Layout(NamedTuple):
    """Where each scale's quantities go in a descriptor row: per scale the first column of its
    serialised channels, eigenvalue ratios, two-plane fits and roughness, None where absent."""

    cnc: int | None
    eigenvalues: int | None = None
    fit: int | None = None
    roughness: int | None = None


def _prefix_columns(hood: Neighbourhood, largest: Neighbourhood) -> bool:
    """Whether ``hood`` is the first columns of ``largest`` (the same memory, read the same
    way), as ``din_neighbourhoods`` and ``knn_neighbourhoods`` return every scale."""
    a, b = hood.indices, largest.indices
    return (
        a.shape[0] == b.shape[0]
        and a.shape[1] <= b.shape[1]
        and a.strides == b.strides
        and a.__array_interface__["data"][0] == b.__array_interface__["data"][0]
        and hood.levels.strides == largest.levels.strides
        and hood.levels.__array_interface__["data"][0]
        == largest.levels.__array_interface__["data"][0]
    )


def describe_neighbourhoods(
    data: np.ndarray,
    neighbourhoods: list[Neighbourhood],
    layouts: list[Layout],
    out: np.ndarray,
    *,
    unit: float,
    rows: slice | np.ndarray = slice(None),
    serialization: str = "distance",
    features: tuple[str, ...] = ("cnc",),
    fit_columns: tuple[int, ...] = (),
    roughness: float = 0.0,
) -> np.ndarray:
    """Fill ``out`` with the CNC channels, eigenvalue ratios, two-plane fits and roughness of
    some rows (a slice, or an index array) at every scale, in one pass over each point's
    largest neighbourhood (each neighbour's row of ``data`` is read once for all).

    data : ``neighbour_data(points, normals, smooth_normals, ...)``.
    neighbourhoods : one per scale, each the first columns of the largest (as
        ``din_neighbourhoods`` and ``knn_neighbourhoods`` return them).
    layouts : one ``Layout`` per scale: where its quantities go in a row of ``out``.
    out : (rows, width) float32, rows may be strided (a view into a larger matrix).
    fit_columns : the first column in ``data`` of each normal set to fit (see
        ``edgefit.edge_fit``), 3 columns of ``out`` each.
    Returns ``out``.
    """
    if len(neighbourhoods) != len(layouts) or not neighbourhoods:
        raise ValueError("need one layout per neighbourhood, and at least one")
    largest = max(neighbourhoods, key=lambda h: h.indices.shape[1])
    if not all(_prefix_columns(h, largest) for h in neighbourhoods):
        raise ValueError("each neighbourhood must be the first columns of the largest")
    n_points = len(largest.indices)
    if isinstance(rows, slice):
        centres = np.arange(*rows.indices(n_points), dtype=np.int64)
    else:
        centres = np.asarray(rows, dtype=np.int64)
        if len(centres) and not 0 <= centres.min() <= centres.max() < n_points:
            raise ValueError(f"rows must be in 0..{n_points - 1}")
    if out.ndim != 2 or len(out) != len(centres) or out.dtype != np.float32:
        raise ValueError(
            f"out must be ({len(centres)}, width) float32, got {out.shape} {out.dtype}"
        )
    _neighbourhood_kernel(
        data,
        largest.indices,  # whole (views, not gathered copies): read at the centres
        largest.levels,
        centres,
        np.asarray([h.indices.shape[1] for h in neighbourhoods], dtype=np.int64),
        np.asarray([[-1 if c is None else c for c in lay] for lay in layouts], dtype=np.int64),
        np.asarray(fit_columns, dtype=np.int64),
        float(unit),
        EDGE_FIT_CAP,
        serialization == "value",
        np.asarray([FEATURES.index(f) for f in features], dtype=np.int64),
        float(roughness),
        out,
    )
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
) -> np.ndarray:
    """Per-point descriptor over one neighbourhood scale.

    points : (n, 3) float; normals : (n, 3) unit, unoriented; neighbourhood : size s.
    unit : length that distances are divided by (the pipeline's estimated spacing h).
    serialization : "distance" sorts entries by Euclidean distance to the centre (the paper's
        default), "value" by CNC, largest first.
    smooth_normals : (n, 3) unit normals of a larger scale, needed for the "cnc_smooth" channel.
    Returns (n, s, c) float32 with the channels of ``features`` in order.
    """
    if serialization not in ("distance", "value"):
        raise ValueError(f"serialization must be 'distance' or 'value', got {serialization!r}")
    if unit <= 0:
        raise ValueError(f"unit must be positive, got {unit}")
    if "cnc_smooth" in features and smooth_normals is None:
        raise ValueError("the 'cnc_smooth' channel needs smooth_normals")
    smooth = normals if smooth_normals is None else smooth_normals
    n, s = neighbourhood.indices.shape
    out = np.empty((n, s * len(features)), dtype=np.float32)
    describe_neighbourhoods(
        neighbour_data(points, normals, smooth),
        [neighbourhood],
        [Layout(cnc=0)],
        out,
        unit=unit,
        serialization=serialization,
        features=features,
    )
    return out.reshape(n, s, len(features))


def neighbourhood_eigenvalues(
    points: np.ndarray, neighbourhood: Neighbourhood, rows: slice = slice(None)
) -> np.ndarray:
    """(λ0, λ1) / (λ0 + λ1 + λ2) of each neighbourhood's covariance (centre included), ascending.

    λ0/Σ is the surface variation (0 on a plane, up to 1/3 at a corner); λ1/Σ tells an edge
    (one spread direction fewer) from a corner. Returns (n, 2) float32.
    """
    start, stop, _ = rows.indices(len(neighbourhood.indices))
    out = np.empty((stop - start, 2), dtype=np.float32)
    return describe_neighbourhoods(
        neighbour_data(points),
        [neighbourhood],
        [Layout(cnc=None, eigenvalues=0)],
        out,
        unit=1.0,
        rows=slice(start, stop),
    )
