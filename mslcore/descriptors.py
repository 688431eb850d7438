"""CNC descriptors (Eqs. 6-8): |cos| of normal angles over each neighbourhood, serialised.

Beside the paper's CNC, each neighbour can carry its distance to the centre (in units of the
estimated spacing h), its wavefront level and its height above the centre's tangent plane:
cheap, scale-free channels that tell the network where on the patch each normal sits and how
the patch itself bends.
"""

from __future__ import annotations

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
    data, fit_columns, indices, levels, centres, unit, cap, by_value, channels, cnc, eig, fit
):
    """Every per-neighbourhood quantity of the rows ``centres`` (n,) from one gather per point
    (``indices`` and ``levels``: every row's neighbourhoods, read at the centres' rows).

    data : (N, 3 + 3 k) float64, per point its position then k unit normal sets (set 0: the
        normals, set 1: the smooth normals of the "cnc_smooth" channel).
    cnc : (n, s, c) float32 serialised neighbour channels, or empty to skip;
    eig : (n, 2) float32 eigenvalue ratios, or empty; fit : (n, 3 len(fit_columns)) float32
        two-plane fits on the normal sets starting at ``fit_columns``, or empty.
    """
    n, s = centres.shape[0], indices.shape[1]
    m, width = s + 1, data.shape[1]
    n_channels = channels.shape[0]
    do_cnc, do_eig = cnc.shape[0] > 0, eig.shape[0] > 0
    all_channels = n_channels == len(FEATURES)
    for k in range(n_channels):
        all_channels &= channels[k] == k
    n_fits = fit_columns.shape[0] if fit.shape[0] > 0 else 0
    bits = 1
    while (1 << bits) < s:
        bits += 1
    low = np.int64((1 << bits) - 1)
    inv_unit = 1.0 / unit
    n_blocks = min(n, 64)
    block = (n + n_blocks - 1) // n_blocks
    for b in nb.prange(n_blocks):
        g = np.empty((width, m))  # the patch: entry s is the centre; positions relative to it
        key = np.empty(s)
        packed = np.empty(s, dtype=np.int64)
        rank = np.empty(s, dtype=np.int64)
        order = np.empty(s, dtype=np.int64)
        ch = np.empty((len(FEATURES), s))  # each neighbour's channels, in slot order
        wa = np.empty(m)
        for i in range(b * block, min(n, (b + 1) * block)):
            p = centres[i]
            cx, cy, cz = data[p, 0], data[p, 1], data[p, 2]
            for t in range(s):
                j = indices[p, t]
                g[0, t] = data[j, 0] - cx
                g[1, t] = data[j, 1] - cy
                g[2, t] = data[j, 2] - cz
            if width >= 9:  # the pipeline's layout, unrolled
                for t in range(s):
                    j = indices[p, t]
                    g[3, t], g[4, t], g[5, t] = data[j, 3], data[j, 4], data[j, 5]
                    g[6, t], g[7, t], g[8, t] = data[j, 6], data[j, 7], data[j, 8]
            for c in range(9 if width >= 9 else 3, width):
                for t in range(s):
                    g[c, t] = data[indices[p, t], c]
            g[0, s] = g[1, s] = g[2, s] = 0.0
            for c in range(3, width):
                g[c, s] = data[p, c]
            if do_cnc:
                ax, ay, az = g[3, s], g[4, s], g[5, s]
                sx, sy, sz = g[6, s], g[7, s], g[8, s]
                for t in range(s):
                    if by_value:
                        c = ax * g[3, t] + ay * g[4, t] + az * g[5, t]
                        key[t] = -min(abs(c), 1.0)
                    else:
                        key[t] = g[0, t] * g[0, t] + g[1, t] * g[1, t] + g[2, t] * g[2, t]
                _distance_ranks(key, packed, rank, order, low, bits)
                for t in range(s):  # every channel in slot order (vectorised)...
                    dx, dy, dz = g[0, t], g[1, t], g[2, t]
                    c = ax * g[3, t] + ay * g[4, t] + az * g[5, t]
                    ch[0, t] = min(abs(c), 1.0)
                    ch[1, t] = np.sqrt(dx * dx + dy * dy + dz * dz) * inv_unit
                    ch[2, t] = levels[p, t]
                    ch[3, t] = abs(dx * ax + dy * ay + dz * az) * inv_unit
                    c = sx * g[6, t] + sy * g[7, t] + sz * g[8, t]
                    ch[4, t] = min(abs(c), 1.0)
                if all_channels:  # ...then copied into their serialised slots
                    for q in range(s):
                        t = order[q]
                        cnc[i, q, 0] = ch[0, t]
                        cnc[i, q, 1] = ch[1, t]
                        cnc[i, q, 2] = ch[2, t]
                        cnc[i, q, 3] = ch[3, t]
                        cnc[i, q, 4] = ch[4, t]
                else:
                    for q in range(s):
                        t = order[q]
                        for k in range(n_channels):
                            cnc[i, q, k] = ch[channels[k], t]
            if do_eig:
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
                eig[i, 0] = max(e0, 0.0) / total
                eig[i, 1] = max(e1, 0.0) / total
            for f in range(n_fits):
                c = fit_columns[f]
                d, cos, res = _fit_patch(g[0], g[1], g[2], g[c], g[c + 1], g[c + 2], wa, unit, cap)
                fit[i, 3 * f], fit[i, 3 * f + 1], fit[i, 3 * f + 2] = d, cos, res
    return cnc


def neighbour_data(points: np.ndarray, *normal_sets: np.ndarray) -> np.ndarray:
    """(n, 3 + 3 k) float64: each point's position and its k normal sets side by side, the
    layout the neighbourhood kernel gathers one row per neighbour from."""
    return np.ascontiguousarray(np.hstack([points, *normal_sets]), dtype=np.float64)


_NO_FLOATS = np.empty((0, 0), dtype=np.float32)
_NO_COLUMNS = np.empty(0, dtype=np.int64)


def describe_neighbourhoods(
    data: np.ndarray,
    neighbourhood: Neighbourhood,
    *,
    unit: float,
    rows: slice | np.ndarray = slice(None),
    serialization: str = "distance",
    features: tuple[str, ...] = ("cnc",),
    cnc_out: np.ndarray | None = None,
    eigenvalues_out: np.ndarray | None = None,
    fit_columns: tuple[int, ...] = (),
    fit_out: np.ndarray | None = None,
) -> None:
    """Fill the CNC channels, eigenvalue ratios and two-plane fits of some rows (a slice, or
    an index array) in one pass over each neighbourhood (each neighbour's row of ``data`` is
    read once for all three).

    data : ``neighbour_data(points, normals, smooth_normals, ...)``.
    cnc_out : (rows, s, len(features)) float32 to fill (see ``cnc_descriptors``), or None.
    eigenvalues_out : (rows, 2) float32 (see ``neighbourhood_eigenvalues``), or None.
    fit_columns, fit_out : the first column in ``data`` of each normal set to fit, and the
        (rows, 3 len(fit_columns)) float32 to fill (see ``edgefit.edge_fit``).
    Any ``out`` may be a strided view into a larger matrix.
    """
    if isinstance(rows, slice):
        centres = np.arange(*rows.indices(len(neighbourhood.indices)), dtype=np.int64)
    else:
        centres = np.asarray(rows, dtype=np.int64)
        if len(centres) and not 0 <= centres.min() <= centres.max() < len(neighbourhood.indices):
            raise ValueError(f"rows must be in 0..{len(neighbourhood.indices) - 1}")
    channels = np.asarray([FEATURES.index(f) for f in features], dtype=np.int64)
    _neighbourhood_kernel(
        data,
        np.asarray(fit_columns, dtype=np.int64) if fit_columns else _NO_COLUMNS,
        neighbourhood.indices,  # whole (views, not gathered copies): read at the centres
        neighbourhood.levels,
        centres,
        float(unit),
        EDGE_FIT_CAP,
        serialization == "value",
        channels,
        _NO_FLOATS.reshape(0, 0, 0) if cnc_out is None else cnc_out,
        _NO_FLOATS if eigenvalues_out is None else eigenvalues_out,
        _NO_FLOATS if fit_out is None else fit_out,
    )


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
    describe_neighbourhoods(
        neighbour_data(points, normals, smooth),
        neighbourhood,
        unit=unit,
        rows=slice(start, stop),
        serialization=serialization,
        features=features,
        cnc_out=out,
    )
    return out


def neighbourhood_eigenvalues(
    points: np.ndarray, neighbourhood: Neighbourhood, rows: slice = slice(None)
) -> np.ndarray:
    """(λ0, λ1) / (λ0 + λ1 + λ2) of each neighbourhood's covariance (centre included), ascending.

    λ0/Σ is the surface variation (0 on a plane, up to 1/3 at a corner); λ1/Σ tells an edge
    (one spread direction fewer) from a corner. Returns (n, 2) float32.
    """
    start, stop, _ = rows.indices(len(neighbourhood.indices))
    out = np.empty((stop - start, 2), dtype=np.float32)
    describe_neighbourhoods(
        neighbour_data(points),
        neighbourhood,
        unit=1.0,
        rows=slice(start, stop),
        eigenvalues_out=out,
    )
    return out
