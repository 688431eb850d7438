"""Stray points of a simulated scan, in free space in front of the surface (dust, multipath
returns): small floating clusters and isolated points, each at least a few spacings from the
mesh by its exact distance (``distance_to_mesh``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit, prange
from scipy.spatial import cKDTree

from mslcore.training.shapes import ShapeError

if TYPE_CHECKING:
    from mslcore.training.scan import ScanOptions
    from mslcore.training.scan_views import Camera, Render

__all__ = ["distance_to_mesh", "place_strays"]

_MAX_STRAY_ROUNDS = 40


def place_strays(
    count: int,
    renders: list[Render],
    cameras: list[Camera],
    triangles: np.ndarray,
    centre: np.ndarray,
    radius: float,
    diagonal: float,
    spacing: float,
    surface: np.ndarray,
    options: ScanOptions,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Stray points in free space in front of the surface, at least ``stray_min_distance`` h from
    it: clusters first (whole ones), then isolated points; their positions (count, 3) and views."""
    if count == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    clustered = int(round(options.cluster_share * count))
    sizes = []
    while sum(sizes) < clustered:
        sizes.append(
            min(
                int(rng.integers(options.cluster_size[0], options.cluster_size[1] + 1)),
                clustered - sum(sizes),
            )
        )
    isolated = count - clustered
    tree = cKDTree(surface)
    min_distance = options.stray_min_distance * spacing
    outer = radius + options.stray_margin * diagonal
    chunks, views = [], []

    # clusters: a centre well in front of a hit along its ray, points within the spread
    spread = options.cluster_spread * spacing
    need = len(sizes)
    for _ in range(_MAX_STRAY_ROUNDS):
        if need == 0:
            break
        v, ray, depth = _random_rays(renders, 4 * need, rng, hits_only=True)
        offset = rng.uniform(*options.cluster_offset, len(v)) * spacing
        norms = np.linalg.norm(ray, axis=1)
        t = depth - offset / norms  # the ray's own parameter (forward component 1)
        ok = t > 0
        base = np.array([cameras[i].sensor for i in v])
        centres = base + t[:, None] * ray
        ok &= np.linalg.norm(centres - centre, axis=1) <= outer
        ok &= _far(centres, tree, triangles, min_distance + 2 * spread)
        for i in np.flatnonzero(ok)[:need]:
            size = sizes[len(sizes) - need]
            offsets = rng.normal(size=(size, 3)) * spread
            lengths = np.linalg.norm(offsets, axis=1, keepdims=True)
            offsets *= np.minimum(1.0, 2 * spread / np.maximum(lengths, 1e-300))
            chunks.append(centres[i] + offsets)
            views.append(np.full(size, v[i], dtype=np.int64))
            need -= 1
    if need:
        raise ShapeError(f"could not place {need} stray clusters in free space")

    # isolated: anywhere along a ray, before its hit, inside the grown bounding sphere
    need = isolated
    for _ in range(_MAX_STRAY_ROUNDS):
        if need == 0:
            break
        v, ray, depth = _random_rays(renders, 4 * need, rng, hits_only=False)
        base = np.array([cameras[i].sensor for i in v])
        # the ray's span inside the grown sphere: |base + t ray - centre| <= outer
        oc = base - centre
        aa = np.einsum("ij,ij->i", ray, ray)
        bb = np.einsum("ij,ij->i", oc, ray)
        cc = np.einsum("ij,ij->i", oc, oc) - outer**2
        disc = bb * bb - aa * cc
        ok = disc > 0
        root = np.sqrt(np.maximum(disc, 0))
        t0, t1 = (-bb - root) / aa, np.minimum((-bb + root) / aa, depth)
        ok &= t1 > t0
        t = t0 + rng.uniform(size=len(v)) * (t1 - t0)
        found = base + t[:, None] * ray
        ok &= _far(found, tree, triangles, min_distance)
        take = np.flatnonzero(ok)[:need]
        chunks.append(found[take])
        views.append(v[take])
        need -= len(take)
    if need:
        raise ShapeError(f"could not place {need} isolated stray points in free space")
    return np.concatenate(chunks), np.concatenate(views)


def _random_rays(
    renders: list[Render], count: int, rng: np.random.Generator, *, hits_only: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random pixel rays of random views: view (m,), ray (m, 3), first-hit depth (m,) (inf:
    none)."""
    v = rng.integers(len(renders), size=count)
    rays = np.empty((count, 3))
    depth = np.empty(count)
    for i, render in enumerate(renders):
        mine = np.flatnonzero(v == i)
        flat_depth = render.depth.ravel()
        pool = np.flatnonzero(np.isfinite(flat_depth)) if hits_only else None
        if hits_only and len(pool) == 0:
            pool = np.arange(flat_depth.size)
        pick = (
            rng.choice(pool, len(mine))
            if hits_only
            else rng.integers(flat_depth.size, size=len(mine))
        )
        rays[mine] = render.rays.reshape(-1, 3)[pick]
        depth[mine] = flat_depth[pick]
    return v, rays, depth


def _far(points: np.ndarray, tree: cKDTree, triangles: np.ndarray, limit: float) -> np.ndarray:
    """Which points lie at least ``limit`` from the mesh: the nearest scanned surface point
    rules out the close ones (it is on the mesh), the exact distance decides the rest."""
    near, _ = tree.query(points, k=1, distance_upper_bound=limit)
    maybe = ~np.isfinite(near)
    out = np.zeros(len(points), dtype=bool)
    if maybe.any():
        out[maybe] = distance_to_mesh(points[maybe], triangles) >= limit
    return out


def distance_to_mesh(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Exact distance of each point to a triangle soup (brute force: for a few hundred points).

    Parameters
    ----------
    points : (m, 3) float
    triangles : (f, 3, 3) float
        Triangle corners, e.g. ``mesh.vertices[mesh.faces]``.

    Returns
    -------
    (m,) float64
    """
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    triangles = np.ascontiguousarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    if len(triangles) == 0:
        return np.full(len(points), np.inf)
    return _distance_to_triangles(points, triangles)


@njit(cache=True, inline="always")
def _dot(ax, ay, az, bx, by, bz):
    return ax * bx + ay * by + az * bz


@njit(cache=True)
def _point_triangle_d2(p, t):
    """Squared distance from p (3,) to triangle t (3, 3) (Ericson, Real-Time Collision Detection
    5.1.5), in scalars: no array is allocated."""
    ax, ay, az = t[0, 0], t[0, 1], t[0, 2]
    abx, aby, abz = t[1, 0] - ax, t[1, 1] - ay, t[1, 2] - az
    acx, acy, acz = t[2, 0] - ax, t[2, 1] - ay, t[2, 2] - az
    apx, apy, apz = p[0] - ax, p[1] - ay, p[2] - az
    d1 = _dot(abx, aby, abz, apx, apy, apz)
    d2 = _dot(acx, acy, acz, apx, apy, apz)
    # the closest point as a + u ab + w ac
    if d1 <= 0.0 and d2 <= 0.0:
        u, w = 0.0, 0.0
    else:
        bpx, bpy, bpz = apx - abx, apy - aby, apz - abz
        d3 = _dot(abx, aby, abz, bpx, bpy, bpz)
        d4 = _dot(acx, acy, acz, bpx, bpy, bpz)
        cpx, cpy, cpz = apx - acx, apy - acy, apz - acz
        d5 = _dot(abx, aby, abz, cpx, cpy, cpz)
        d6 = _dot(acx, acy, acz, cpx, cpy, cpz)
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:
            u, w = 1.0, 0.0
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
            u, w = d1 / (d1 - d3), 0.0
        elif d6 >= 0.0 and d5 <= d6:
            u, w = 0.0, 1.0
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
            u, w = 0.0, d2 / (d2 - d6)
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
            w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            u = 1.0 - w
        else:
            denom = 1.0 / (va + vb + vc)
            u, w = vb * denom, vc * denom
    dx = apx - u * abx - w * acx
    dy = apy - u * aby - w * acy
    dz = apz - u * abz - w * acz
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, parallel=True)
def _distance_to_triangles(points, triangles):
    out = np.empty(len(points))
    for q in prange(len(points)):
        p = points[q]
        best = np.inf
        for k in range(len(triangles)):
            d2 = _point_triangle_d2(p, triangles[k])
            if d2 < best:
                best = d2
        out[q] = np.sqrt(best)
    return out
