"""Sampling a labeled cloud from a normalised mesh: uniform, blue-noise, a density ramp, or a
simulated scan (``mslcore.training.scan``), with optional Gaussian noise on top.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from mslcore.training.labels import LabeledCloud, sharp_labels

SAMPLINGS = ("uniform", "blue", "nonuniform", "scan")
"""``"scan"``: a simulated multi-view range scan (``mslcore.training.scan``): occlusion, range
noise, holes, stray points, one view misregistered."""

NONUNIFORM_RATIO = 32.0
"""Densest / sparsest density of ``"nonuniform"`` sampling: an exponential ramp along a random
axis, even in surface area; the 90th / 10th percentile of the local density is then about 7–8."""


def sample_surface(
    mesh: trimesh.Trimesh, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform surface samples: points (n, 3), face indices (n,)."""
    cumulative = np.cumsum(mesh.area_faces)
    faces = np.searchsorted(cumulative, rng.uniform(0, cumulative[-1], n), side="right")
    faces = np.minimum(faces, len(cumulative) - 1)
    u, v = rng.uniform(size=(2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    tri = mesh.vertices[mesh.faces[faces]]
    points = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    return points, faces


def _thin_blue(points: np.ndarray, n: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of a maximal Poisson-disk subset (greedy in random priority, in parallel rounds)."""
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    priority = rng.permutation(len(points))
    state = np.zeros(len(points), dtype=np.int8)  # 0 active, 1 chosen, -1 removed
    while pairs.size:
        best = priority.copy()
        np.maximum.at(best, pairs[:, 0], priority[pairs[:, 1]])
        np.maximum.at(best, pairs[:, 1], priority[pairs[:, 0]])
        winners = (state == 0) & (best == priority)
        state[winners] = 1
        hit = winners[pairs[:, 0]] | winners[pairs[:, 1]]
        losers = np.concatenate(
            [pairs[hit & winners[pairs[:, 0]], 1], pairs[hit & winners[pairs[:, 1]], 0]]
        )
        state[losers] = -1
        pairs = pairs[(state[pairs[:, 0]] == 0) & (state[pairs[:, 1]] == 0)]
    chosen = np.flatnonzero(state >= 0)
    if len(chosen) > n:
        chosen = np.sort(rng.choice(chosen, n, replace=False))
    return chosen


def sample_cloud(
    mesh: trimesh.Trimesh,
    sharp_segments: np.ndarray,
    n_points: int,
    *,
    sampling: str = "uniform",
    noise: float = 0.0,
    seed: int = 0,
    name: str | None = None,
) -> LabeledCloud:
    """Sample a labeled cloud from a normalised mesh.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Normalised (bbox diagonal 1), e.g. from ``make_mesh``.
    sharp_segments : (k, 2, 3) float
        Its sharp curves.
    n_points : int
        Number of points (exact).
    sampling : {"uniform", "blue", "nonuniform", "scan"}
        Random, Poisson-disk-like, density ramped ``NONUNIFORM_RATIO``× along a random axis, or a
        simulated scan (``mslcore.training.scan.scan_cloud``, default options; ``stray`` set).
    noise : float
        Gaussian σ per axis as a fraction of the bbox diagonal; moves points, never labels (for a
        scan, on top of its own range noise).
    seed : int
        Sampling seed; the noise stream is separate, so clouds with the same seed and different
        noise share their clean points and labels.
    name : str, optional
        Cloud name (default ``"mesh-{seed}-{sampling}-n{noise}"``).

    Returns
    -------
    LabeledCloud
    """
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {SAMPLINGS}, got {sampling!r}")
    if n_points < 1:
        raise ValueError(f"n_points must be positive, got {n_points}")
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    if name is None:
        name = f"mesh-{seed}-{sampling}-n{noise:g}"
    if sampling == "scan":
        from mslcore.training.scan import scan_cloud

        cloud = scan_cloud(mesh, sharp_segments, n_points, seed=seed, name=name)
        if noise > 0:
            extra = noise * np.random.default_rng([int(seed), 2]).standard_normal(
                cloud.points.shape
            )
            cloud = cloud._replace(points=cloud.points + extra)
        return cloud
    rng = np.random.default_rng([int(seed), 1])
    area = float(mesh.area)
    spacing = float(np.sqrt(area / n_points))
    if sampling == "uniform":
        points, faces = sample_surface(mesh, n_points, rng)
    elif sampling == "blue":
        radius = 0.75 * spacing
        while True:
            candidates, cand_faces = sample_surface(mesh, 4 * n_points, rng)
            keep = _thin_blue(candidates, n_points, radius, rng)
            if len(keep) == n_points:
                break
            radius *= 0.9
        points, faces = candidates[keep], cand_faces[keep]
    else:
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        # t = the fraction of the surface area below the point along the direction, so that the
        # density R**-t spans its whole range evenly over the surface whatever its shape
        proj = mesh.triangles_center @ direction
        order = np.argsort(proj)
        cdf = np.cumsum(mesh.area_faces[order]) / area
        chunks_p, chunks_f = [], []
        have = 0
        while have < n_points:
            cand, cand_faces = sample_surface(mesh, 4 * n_points, rng)
            t = np.interp(cand @ direction, proj[order], cdf)
            keep = rng.uniform(size=len(cand)) < NONUNIFORM_RATIO ** (-t)
            chunks_p.append(cand[keep])
            chunks_f.append(cand_faces[keep])
            have += int(keep.sum())
        points = np.concatenate(chunks_p)[:n_points]
        faces = np.concatenate(chunks_f)[:n_points]
    normals = np.asarray(mesh.face_normals, dtype=np.float32)[faces]
    labels = sharp_labels(points, sharp_segments, spacing)
    noisy = points
    if noise > 0:
        noisy = points + noise * np.random.default_rng([int(seed), 2]).standard_normal(points.shape)
    return LabeledCloud(
        points=noisy,
        clean_points=points,
        normals=normals,
        labels=labels,
        spacing=spacing,
        sharp_segments=np.asarray(sharp_segments, dtype=np.float64).reshape(-1, 2, 3),
        name=name,
    )
