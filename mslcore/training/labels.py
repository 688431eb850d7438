"""Ground truth of the generated shapes (BENCHMARKS.md's rule) and the labeled cloud type.

Sharp curves are the mesh edges whose dihedral angle exceeds 30°; with ``h = sqrt(area / n)`` a
point is sharp iff its *clean* position lies within ``1.0 · h`` of a sharp curve. Labels always
come from clean positions, so noise moves points, never labels.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import trimesh
from scipy.spatial import cKDTree

SHARP_ANGLE_DEG = 30.0
"""Dihedral angle above which a mesh edge is a sharp curve."""

BAND = 1.0
"""A point is sharp iff within ``BAND * h`` of a sharp curve."""


class LabeledCloud(NamedTuple):
    """A sampled shape with per-point ground truth.

    Attributes
    ----------
    points : (n, 3) float64
        Noisy positions (equal to ``clean_points`` when noise is 0).
    clean_points : (n, 3) float64
        Positions on the surface.
    normals : (n, 3) float32
        True (face) normals at ``clean_points``.
    labels : (n,) bool
        Sharp by the BENCHMARK rule, from the clean positions.
    spacing : float
        Nominal spacing ``h = sqrt(area / n)``.
    sharp_segments : (k, 2, 3) float64
        The sharp mesh edges (normalised coordinates).
    name : str
        E.g. ``"shape-000123-uniform-n0.0012"``.
    stray : (n,) bool or None
        Truth of the stray points (off the surface; never sharp, their own ``clean_points``,
        zero normals) of a ``"scan"`` cloud; None for the other samplings, which have none.
    """

    points: np.ndarray
    clean_points: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    spacing: float
    sharp_segments: np.ndarray
    name: str
    stray: np.ndarray | None = None


def mesh_sharp_segments(mesh: trimesh.Trimesh, angle_deg: float = SHARP_ANGLE_DEG) -> np.ndarray:
    """Edges of a mesh whose dihedral angle exceeds ``angle_deg``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Vertices should be merged so that face adjacency is right.
    angle_deg : float
        Threshold on the angle between the two face normals.

    Returns
    -------
    (k, 2, 3) float64
        Segment end points.
    """
    if len(mesh.faces) == 0:
        return np.zeros((0, 2, 3))
    sharp = mesh.face_adjacency_angles > np.radians(angle_deg)
    return np.asarray(mesh.vertices, dtype=np.float64)[mesh.face_adjacency_edges[sharp]]


def sharp_labels(
    points: np.ndarray, sharp_segments: np.ndarray, spacing: float, *, band: float = BAND
) -> np.ndarray:
    """The BENCHMARK rule: a point is sharp iff within ``band * spacing`` of a sharp segment.

    Segments are sampled densely (step ``spacing / 8``); for every point, the segments owning its
    few nearest samples are measured exactly.

    Parameters
    ----------
    points : (n, 3) float
        Clean positions (never noisy ones).
    sharp_segments : (k, 2, 3) float
        Sharp curves as segments.
    spacing : float
        Nominal spacing ``h``.
    band : float
        Band half-width in units of ``spacing``.

    Returns
    -------
    (n,) bool
    """
    points = np.asarray(points, dtype=np.float64)
    segments = np.asarray(sharp_segments, dtype=np.float64).reshape(-1, 2, 3)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    if not spacing > 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    if len(segments) == 0 or len(points) == 0:
        return np.zeros(len(points), dtype=bool)
    radius = band * spacing
    step = spacing / 8.0
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    counts = np.ceil(length / step).astype(np.int64) + 1
    owner = np.repeat(np.arange(len(segments)), counts)
    starts = np.cumsum(counts) - counts
    t = (np.arange(counts.sum()) - starts[owner]) / np.maximum(counts[owner] - 1, 1)
    samples = a[owner] + t[:, None] * ab[owner]
    k = min(4, len(samples))
    dist, idx = cKDTree(samples).query(points, k=k, distance_upper_bound=np.hypot(radius, step))
    dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
    near = np.isfinite(dist[:, 0])
    labels = np.zeros(len(points), dtype=bool)
    if not near.any():
        return labels
    p = points[near][:, None, :]  # (m, 1, 3)
    cand = idx[near]
    valid = cand < len(samples)
    seg = owner[np.where(valid, cand, 0)]  # (m, k)
    sa, sab = a[seg], ab[seg]
    denom = np.maximum(np.einsum("mkd,mkd->mk", sab, sab), 1e-300)
    u = np.clip(np.einsum("mkd,mkd->mk", p - sa, sab) / denom, 0.0, 1.0)
    d = np.linalg.norm(p - (sa + u[..., None] * sab), axis=2)
    d[~valid] = np.inf
    labels[near] = d.min(axis=1) <= radius
    return labels
