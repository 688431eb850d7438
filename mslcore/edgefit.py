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
ITERATIONS = 3  # 2-means rounds; the split settles after two on CAD patches


@nb.njit(cache=True, parallel=True)
def _edge_fit_kernel(points, normals, indices, offset, unit, cap):
    n, s = indices.shape
    out = np.empty((n, 3), dtype=np.float32)
    n_blocks = min(n, 64)
    block = (n + n_blocks - 1) // n_blocks
    for blk in nb.prange(n_blocks):
        in_a = np.empty(s + 1, dtype=np.bool_)
        pos = np.empty((s + 1, 3), dtype=np.float64)  # the patch, gathered once: entry s = p
        nrm = np.empty((s + 1, 3), dtype=np.float64)
        for i in range(blk * block, min(n, (blk + 1) * block)):
            p = offset + i
            for t in range(s + 1):
                q = p if t == s else indices[i, t]
                for c in range(3):
                    pos[t, c] = points[q, c]
                    nrm[t, c] = normals[q, c]
            ax, ay, az = nrm[s, 0], nrm[s, 1], nrm[s, 2]
            # seed the second group with the neighbour normal least aligned with the centre's
            least, seed = 2.0, s
            for t in range(s):
                c = abs(ax * nrm[t, 0] + ay * nrm[t, 1] + az * nrm[t, 2])
                if c < least:
                    least, seed = c, t
            bx, by, bz = nrm[seed, 0], nrm[seed, 1], nrm[seed, 2]
            count_b = 0
            for _ in range(ITERATIONS):
                sax = say = saz = sbx = sby = sbz = 0.0
                count_b = 0
                for t in range(s + 1):
                    nx, ny, nz = nrm[t, 0], nrm[t, 1], nrm[t, 2]
                    ca = ax * nx + ay * ny + az * nz
                    cb = bx * nx + by * ny + bz * nz
                    if abs(ca) >= abs(cb):
                        sign = 1.0 if ca >= 0 else -1.0
                        sax += sign * nx
                        say += sign * ny
                        saz += sign * nz
                        in_a[t] = True
                    else:
                        sign = 1.0 if cb >= 0 else -1.0
                        sbx += sign * nx
                        sby += sign * ny
                        sbz += sign * nz
                        in_a[t] = False
                        count_b += 1
                norm_a = np.sqrt(sax * sax + say * say + saz * saz)
                if norm_a > 0:
                    ax, ay, az = sax / norm_a, say / norm_a, saz / norm_a
                if count_b == 0:
                    break
                norm_b = np.sqrt(sbx * sbx + sby * sby + sbz * sbz)
                bx, by, bz = sbx / norm_b, sby / norm_b, sbz / norm_b
            # each group's centroid, then the residual of the points to their group's plane
            cax = cay = caz = cbx = cby = cbz = 0.0
            for t in range(s + 1):
                if in_a[t]:
                    cax += pos[t, 0]
                    cay += pos[t, 1]
                    caz += pos[t, 2]
                else:
                    cbx += pos[t, 0]
                    cby += pos[t, 1]
                    cbz += pos[t, 2]
            count_a = s + 1 - count_b
            cax, cay, caz = cax / count_a, cay / count_a, caz / count_a
            if count_b:
                cbx, cby, cbz = cbx / count_b, cby / count_b, cbz / count_b
            squares = 0.0
            for t in range(s + 1):
                if in_a[t]:
                    d = ax * (pos[t, 0] - cax) + ay * (pos[t, 1] - cay) + az * (pos[t, 2] - caz)
                else:
                    d = bx * (pos[t, 0] - cbx) + by * (pos[t, 1] - cby) + bz * (pos[t, 2] - cbz)
                squares += d * d
            g = ax * bx + ay * by + az * bz if count_b else 1.0
            distance = cap
            if count_a >= 3 and count_b >= 3 and abs(g) < FLAT_COS:
                # offset w from the planes' intersection line to p, in the span of the normals
                u = ax * (pos[s, 0] - cax) + ay * (pos[s, 1] - cay) + az * (pos[s, 2] - caz)
                v = bx * (pos[s, 0] - cbx) + by * (pos[s, 1] - cby) + bz * (pos[s, 2] - cbz)
                det = 1.0 - g * g
                alpha, beta = (u - g * v) / det, (v - g * u) / det
                w2 = alpha * alpha + beta * beta + 2.0 * alpha * beta * g
                distance = min(np.sqrt(max(w2, 0.0)) / unit, cap)
            out[i, 0] = distance
            out[i, 1] = abs(g)
            out[i, 2] = np.sqrt(squares / (s + 1)) / unit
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
    (same unit: noise and curvature)."""
    if unit <= 0:
        raise ValueError(f"unit must be positive, got {unit}")
    return _edge_fit_kernel(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(normals, dtype=np.float64),
        np.ascontiguousarray(neighbourhood.indices[rows]),
        rows.indices(len(neighbourhood.indices))[0],
        float(unit),
        EDGE_FIT_CAP,
    )
