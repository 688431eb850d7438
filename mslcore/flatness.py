"""Points the network need not see: those whose largest neighbourhood is one smooth, full disc.

Far from every edge, a point's largest DIN neighbourhood lies on one smooth surface patch that
surrounds it. The network gives such points almost nothing, and on large smooth clouds they are
many of the points, so ``detect`` leaves them out of the descriptors and the network and gives
them probability 0 (``DetectConfig.skip_flat``; figures in BENCHMARKS.md, "Flat points skip
the network"). A point is flat when its neighbours' centroid lies near it in its tangent plane
(FLAT_OFFSET) and either

- they lie on its tangent plane with their smooth normals along its own (PLANE_HEIGHT,
  PLANE_BEND): a plane, even a noisy one; or
- a quadric height field over the tangent plane fits them closely, and its normals match their
  smooth normals (CURVED_RESIDUAL, CURVED_BEND): a cylinder, a sphere, a fillet wider than the
  neighbourhood. A crease fits no quadric that closely, least of all in its normals.

The centroid test keeps borders out: at the border of a hole, or of a scan's face whose
neighbouring face went unseen, the network finds edges in neighbourhoods that are flat but
one-sided (on validation scans such points lay 1.6-2.5 h from their neighbours' centroid; the
median point inside a surface lies 0.5 h from it). Every test reads the point's own
neighbourhood only, so a tile decides exactly as the whole cloud would.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from mslcore.din import Neighbourhood

PLANE_BEND = 0.004  # mean 1 - |cos| of the neighbours' smooth normals to the centre's (~5 deg)
PLANE_HEIGHT = 0.2  # RMS height of the neighbours above the centre's tangent plane, in h
CURVED_BEND = 0.001  # mean 1 - |cos| of the neighbours' smooth normals to the fitted surface's
CURVED_RESIDUAL = 0.08  # RMS distance of the neighbours from the fitted surface, in h
FLAT_OFFSET = 0.7  # distance from the centre to its neighbours' centroid in its tangent plane, in h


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
    limits = np.array([PLANE_BEND, PLANE_HEIGHT, CURVED_BEND, CURVED_RESIDUAL, FLAT_OFFSET])
    return _flat_kernel(data, neighbourhood.indices[:n_rows], 1.0 / unit, limits)


@nb.njit(cache=True, inline="always")
def _solve_spd(m, r, n):
    """Solve m x = r in place (x in r) for a symmetric positive definite n x n ``m`` by
    elimination without pivoting; False where a pivot vanishes (the neighbours do not span the
    fit)."""
    for p in range(n):
        if not m[p, p] > 1e-9 * (1.0 + abs(m[0, 0])):
            return False
        for q in range(p + 1, n):
            f = m[q, p] / m[p, p]
            for c in range(p, n):
                m[q, c] -= f * m[p, c]
            r[q] -= f * r[p]
    for p in range(n - 1, -1, -1):
        x = r[p]
        for c in range(p + 1, n):
            x -= m[p, c] * r[c]
        r[p] = x / m[p, p]
    return True


@nb.njit(cache=True)
def _tangent_frame(nx, ny, nz):
    """Two unit vectors (u, v) across the unit normal n, so that (u, v, n) is a frame."""
    if abs(nx) < 0.9:  # u: any unit vector across n
        ux, uy, uz = 0.0, -nz, ny
    else:
        ux, uy, uz = nz, 0.0, -nx
    norm = np.sqrt(ux * ux + uy * uy + uz * uz)
    ux, uy, uz = ux / norm, uy / norm, uz / norm
    return (ux, uy, uz), (ny * uz - nz * uy, nz * ux - nx * uz, nx * uy - ny * ux)


@nb.njit(cache=True)
def _in_frame(data, i, j, inv_unit, u, v, n):
    """(a, b, c): point j's offset from point i in i's frame (u, v, n), in units of h."""
    dx = (data[j, 0] - data[i, 0]) * inv_unit
    dy = (data[j, 1] - data[i, 1]) * inv_unit
    dz = (data[j, 2] - data[i, 2]) * inv_unit
    return (
        dx * u[0] + dy * u[1] + dz * u[2],
        dx * v[0] + dy * v[1] + dz * v[2],
        dx * n[0] + dy * n[1] + dz * n[2],
    )


@nb.njit(cache=True, parallel=True, fastmath=True)
def _flat_kernel(data, indices, inv_unit, limits):
    """Per row: in the centre's tangent frame (u, v, its normal n), a neighbour at (a, b) lies at
    height c; the plane is c = 0, the fitted surface c = k . (a^2, ab, b^2, a, b) (least squares),
    whose normal at (a, b) is n - grad c."""
    plane_bend, plane_height, curved_bend, curved_residual, max_offset = limits
    n, s = indices.shape
    out = np.zeros(n, dtype=np.bool_)
    n_blocks = min(n, 64)
    block = (n + n_blocks - 1) // max(n_blocks, 1)
    for blk in nb.prange(n_blocks):
        m = np.empty((5, 5))  # the fit's normal equations, reused by this block's rows
        r = np.empty(5)
        f = np.empty(5)
        for i in range(blk * block, min(n, (blk + 1) * block)):
            normal = (data[i, 3], data[i, 4], data[i, 5])
            sx, sy, sz = data[i, 6], data[i, 7], data[i, 8]
            u, v = _tangent_frame(normal[0], normal[1], normal[2])
            bend = sum_a = sum_b = cc = 0.0
            for t in range(s):
                j = indices[i, t]
                a, b, c = _in_frame(data, i, j, inv_unit, u, v, normal)
                bend += 1.0 - abs(sx * data[j, 6] + sy * data[j, 7] + sz * data[j, 8])
                sum_a += a
                sum_b += b
                cc += c * c
            if np.sqrt(sum_a * sum_a + sum_b * sum_b) / s >= max_offset:
                continue  # one-sided: a border, maybe of a face whose neighbour went unseen
            if bend / s < plane_bend and np.sqrt(cc / s) < plane_height:
                out[i] = True
                continue
            # the fit's normal equations: features (a^2, ab, b^2, a, b), symmetric
            a4 = a3b = a2b2 = ab3 = b4 = a3 = a2b = ab2 = b3 = a2 = ab_ = b2 = 0.0
            ca2 = cab = cb2 = ca = cb = 0.0
            for t in range(s):
                j = indices[i, t]
                a, b, c = _in_frame(data, i, j, inv_unit, u, v, normal)
                aa, abv, bb = a * a, a * b, b * b
                a4 += aa * aa
                a3b += aa * abv
                a2b2 += aa * bb
                ab3 += abv * bb
                b4 += bb * bb
                a3 += aa * a
                a2b += aa * b
                ab2 += a * bb
                b3 += bb * b
                a2 += aa
                ab_ += abv
                b2 += bb
                ca2 += c * aa
                cab += c * abv
                cb2 += c * bb
                ca += c * a
                cb += c * b
            m[0, 0], m[0, 1], m[0, 2], m[0, 3], m[0, 4] = a4, a3b, a2b2, a3, a2b
            m[1, 1], m[1, 2], m[1, 3], m[1, 4] = a2b2, ab3, a2b, ab2
            m[2, 2], m[2, 3], m[2, 4] = b4, ab2, b3
            m[3, 3], m[3, 4], m[4, 4] = a2, ab_, b2
            for p in range(5):
                for q in range(p):
                    m[p, q] = m[q, p]
            r[0], r[1], r[2], r[3], r[4] = ca2, cab, cb2, ca, cb
            rhs = cc  # sum c^2 - k . r is the fit's sum of squared residuals
            for p in range(5):
                f[p] = r[p]
            if not _solve_spd(m, r, 5):
                continue
            for p in range(5):
                rhs -= r[p] * f[p]
            if not np.sqrt(max(rhs, 0.0) / s) < curved_residual:
                continue
            bend = 0.0
            for t in range(s):
                j = indices[i, t]
                a, b, _ = _in_frame(data, i, j, inv_unit, u, v, normal)
                ga = 2.0 * r[0] * a + r[1] * b + r[3]
                gb = r[1] * a + 2.0 * r[2] * b + r[4]
                fx = normal[0] - ga * u[0] - gb * v[0]
                fy = normal[1] - ga * u[1] - gb * v[1]
                fz = normal[2] - ga * u[2] - gb * v[2]
                cos = (fx * data[j, 6] + fy * data[j, 7] + fz * data[j, 8]) / np.sqrt(
                    fx * fx + fy * fy + fz * fz
                )
                bend += 1.0 - min(abs(cos), 1.0)
            out[i] = bend / s < curved_bend
    return out
