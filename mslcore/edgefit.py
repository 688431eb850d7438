"""Two-plane fit per neighbourhood: how far a point lies from the edge its patch suggests.

A sharp edge is where two planes meet. Splitting a neighbourhood's normals in two (2-means on
unoriented normals), fitting a plane to each group and intersecting the two gives, per point,
its distance to that edge line, the planes' |cos| and the fit's residual. The distance is the
sub-spacing position the label band (1 h) hinges on; the CNC rows give it only coarsely (the
nearest neighbour across the edge lies anywhere from 0 to 1 h beyond it).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from mslcore.config import EDGE_FIT_CAP
from mslcore.din import Neighbourhood

FLAT_COS = 0.985  # groups whose normals lie within ~10 degrees form no edge
ITERATIONS = 3  # 2-means rounds at most (the shipped model was trained with 3)


@nb.njit(cache=True, fastmath=True, inline="always")
def _fit_patch(px, py, pz, nx, ny, nz, wa, unit, cap):
    """(distance, |cos|, residual) of one gathered patch; entry -1 is the centre itself."""
    m = len(px)
    s = m - 1
    ax, ay, az = nx[s], ny[s], nz[s]
    # seed the second group with the neighbour normal least aligned with the centre's
    least, seed = 2.0, s
    for t in range(s):
        c = abs(ax * nx[t] + ay * ny[t] + az * nz[t])
        if c < least:
            least, seed = c, t
    bx, by, bz = nx[seed], ny[seed], nz[seed]
    count_b = 0.0
    for _ in range(ITERATIONS):
        sax = say = saz = sbx = sby = sbz = 0.0
        count_b = 0.0
        for t in range(m):
            ca = ax * nx[t] + ay * ny[t] + az * nz[t]
            cb = bx * nx[t] + by * ny[t] + bz * nz[t]
            w = 1.0 if abs(ca) >= abs(cb) else 0.0
            ua = w * (1.0 if ca >= 0 else -1.0)
            ub = (1.0 - w) * (1.0 if cb >= 0 else -1.0)
            sax += ua * nx[t]
            say += ua * ny[t]
            saz += ua * nz[t]
            sbx += ub * nx[t]
            sby += ub * ny[t]
            sbz += ub * nz[t]
            count_b += 1.0 - w
            wa[t] = w
        norm_a = np.sqrt(sax * sax + say * say + saz * saz)
        if norm_a > 0:
            ax, ay, az = sax / norm_a, say / norm_a, saz / norm_a
        if count_b == 0:
            break
        norm_b = np.sqrt(sbx * sbx + sby * sby + sbz * sbz)
        bx, by, bz = sbx / norm_b, sby / norm_b, sbz / norm_b
    if count_b == m:  # every normal joined the seed's group: one plane after all
        ax, ay, az = bx, by, bz
        wa[:] = 1.0
        count_b = 0.0
    # each group's centroid, then the residual of the points to their group's plane
    cax = cay = caz = cbx = cby = cbz = 0.0
    for t in range(m):
        cax += wa[t] * px[t]
        cay += wa[t] * py[t]
        caz += wa[t] * pz[t]
        cbx += (1.0 - wa[t]) * px[t]
        cby += (1.0 - wa[t]) * py[t]
        cbz += (1.0 - wa[t]) * pz[t]
    count_a = m - count_b
    cax, cay, caz = cax / count_a, cay / count_a, caz / count_a
    if count_b > 0:
        cbx, cby, cbz = cbx / count_b, cby / count_b, cbz / count_b
    squares = 0.0
    for t in range(m):
        da = ax * (px[t] - cax) + ay * (py[t] - cay) + az * (pz[t] - caz)
        db = bx * (px[t] - cbx) + by * (py[t] - cby) + bz * (pz[t] - cbz)
        d = wa[t] * da + (1.0 - wa[t]) * db
        squares += d * d
    g = ax * bx + ay * by + az * bz if count_b > 0 else 1.0
    distance = cap
    if count_a >= 3 and count_b >= 3 and abs(g) < FLAT_COS:
        # offset w from the planes' intersection line to p, in the span of the normals
        u = ax * (px[s] - cax) + ay * (py[s] - cay) + az * (pz[s] - caz)
        v = bx * (px[s] - cbx) + by * (py[s] - cby) + bz * (pz[s] - cbz)
        det = 1.0 - g * g
        alpha, beta = (u - g * v) / det, (v - g * u) / det
        w2 = alpha * alpha + beta * beta + 2.0 * alpha * beta * g
        distance = min(np.sqrt(max(w2, 0.0)) / unit, cap)
    return distance, abs(g), np.sqrt(squares / m) / unit


@nb.njit(cache=True, parallel=True, fastmath=True)
def _edge_fit_kernel(points, normal_sets, indices, offset, unit, cap):
    n, s = indices.shape
    m, k = s + 1, normal_sets.shape[0]
    out = np.empty((n, 3 * k), dtype=np.float32)
    n_blocks = min(n, 64)
    block = (n + n_blocks - 1) // n_blocks
    for blk in nb.prange(n_blocks):
        # the patch, gathered once per point as separate coordinate arrays: entry s is p itself
        px = np.empty(m)
        py = np.empty(m)
        pz = np.empty(m)
        nx = np.empty(m)
        ny = np.empty(m)
        nz = np.empty(m)
        wa = np.empty(m)  # 1 where the entry belongs to the centre's group A, else 0
        for i in range(blk * block, min(n, (blk + 1) * block)):
            p = offset + i
            for t in range(m):
                q = p if t == s else indices[i, t]
                px[t], py[t], pz[t] = points[q, 0], points[q, 1], points[q, 2]
            for c in range(k):
                normals = normal_sets[c]
                for t in range(m):
                    q = p if t == s else indices[i, t]
                    nx[t], ny[t], nz[t] = normals[q, 0], normals[q, 1], normals[q, 2]
                fit = _fit_patch(px, py, pz, nx, ny, nz, wa, unit, cap)
                out[i, 3 * c], out[i, 3 * c + 1], out[i, 3 * c + 2] = fit
    return out


def edge_fit(
    points: np.ndarray,
    normals: np.ndarray,
    neighbourhood: Neighbourhood,
    *,
    unit: float,
    rows: slice = slice(None),
) -> np.ndarray:
    """(rows, 3) float32 per centre point: distance to the fitted edge line (in units of
    ``unit``, capped at EDGE_FIT_CAP; the cap where the patch is one plane), |cos| between the
    two fitted planes (1 on a plane) and the RMS distance of the points to their group's plane
    (same unit: noise and curvature).

    normals : (n, 3), or (k, n, 3) for k normal sets fitted in one pass over the patches
        (the positions are gathered once): then (rows, 3 k), set by set.
    """
    if unit <= 0:
        raise ValueError(f"unit must be positive, got {unit}")
    normals = np.asarray(normals, dtype=np.float64)
    return _edge_fit_kernel(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(normals.reshape(-1, *normals.shape[-2:])),
        np.ascontiguousarray(neighbourhood.indices[rows]),
        rows.indices(len(neighbourhood.indices))[0],
        float(unit),
        EDGE_FIT_CAP,
    )
