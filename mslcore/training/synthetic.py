"""Synthetic CAD-like shapes with exact sharp-edge ground truth (the BENCHMARK.md rule).

Shapes are CSG (manifold3d) of boxes, cylinders, cones, spheres, tori, extrusions of random
(optionally rounded) polygons and revolutions of random profiles, with drilled holes, bosses,
slots, pockets, chamfers, steps and grooves, randomly proportioned and rotated; a few are smooth
only (sphere, ellipsoid, torus, capsule). Curved surfaces use 96 segments per circle, so their own
facet edges stay far below the 30° sharpness threshold.

Ground truth (BENCHMARK.md): sharp curves are the mesh edges whose dihedral angle exceeds 30°;
with ``h = sqrt(area / n)`` a point is sharp iff its *clean* position lies within ``1.0 · h`` of a
sharp curve. Coordinates are normalised so that the bounding-box diagonal is 1.

manifold3d can crash the process on degenerate input, so ``make_cloud`` and ``generate_clouds``
build every shape in a child process and retry a crashed seed with a derived shape variant.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import sys
import warnings
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool
from typing import NamedTuple

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

SEGMENTS = 96
"""Segments per full circle of every curved primitive."""

SHARP_ANGLE_DEG = 30.0
"""Dihedral angle above which a mesh edge is a sharp curve."""

BAND = 1.0
"""A point is sharp iff within ``BAND * h`` of a sharp curve."""

SAMPLINGS = ("uniform", "blue", "nonuniform", "scan")
"""``"scan"``: a simulated multi-view range scan (``mslcore.training.scan``): occlusion, range noise,
holes, stray points, one view misregistered."""

TRAINING_SEEDS = range(0, 900_000)
VALIDATION_SEEDS = range(900_000, 1_000_000)

TEST_SETS: dict[str, dict] = {
    # The noisy sets are the clean set plus noise: same shapes, same clean samples, same labels.
    "clean": {
        "seeds": range(1_000_000, 1_000_100),
        "n_points": 20_000,
        "sampling": "uniform",
        "noise": 0.0,
    },
    "noise012": {
        "seeds": range(1_000_000, 1_000_100),
        "n_points": 20_000,
        "sampling": "uniform",
        "noise": 0.0012,
    },
    "noise020": {
        "seeds": range(1_000_000, 1_000_100),
        "n_points": 20_000,
        "sampling": "uniform",
        "noise": 0.002,
    },
    "noise030": {
        "seeds": range(1_000_000, 1_000_100),
        "n_points": 20_000,
        "sampling": "uniform",
        "noise": 0.003,
    },
    "sparse": {
        "seeds": range(1_100_000, 1_100_100),
        "n_points": (5_000, 10_000),
        "sampling": "uniform",
        "noise": 0.0,
    },
    "nonuniform": {
        "seeds": range(1_200_000, 1_200_100),
        "n_points": 20_000,
        "sampling": "nonuniform",
        "noise": 0.0,
    },
    # a simulated scan (mslcore.training.scan.ScanOptions defaults): its noise is the sensor's range noise
    "scan": {
        "seeds": range(1_300_000, 1_300_100),
        "n_points": 20_000,
        "sampling": "scan",
        "noise": 0.0,
    },
}
"""The generated BENCHMARK.md test sets; ``n_points`` as a pair is drawn per shape in that range."""

NONUNIFORM_RATIO = 32.0
"""Densest / sparsest density of ``"nonuniform"`` sampling: an exponential ramp along a random
axis, even in surface area; the 90th / 10th percentile of the local density is then about 7–8."""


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


class ShapeError(RuntimeError):
    """A shape could not be built (even after retries)."""


# --------------------------------------------------------------------------- ground truth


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


# --------------------------------------------------------------------------- shapes


def _rounded_polygon(rng: np.random.Generator, scale: float) -> np.ndarray:
    """A random star-shaped polygon (CCW), (m, 2)."""
    m = int(rng.integers(3, 9))
    angles = np.sort(rng.uniform(0, 2 * np.pi, m))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
    if gaps.max() > 0.9 * np.pi:  # keep it star-shaped around the origin
        angles = np.linspace(0, 2 * np.pi, m, endpoint=False) + rng.uniform(-0.25, 0.25, m) * (
            2 * np.pi / m
        )
    radii = rng.uniform(0.55, 1.0, m) * scale
    return np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)


def _cross_section(rng: np.random.Generator, scale: float):
    import manifold3d as m3d

    kind = rng.choice(["polygon", "rectangle", "stadium"], p=[0.5, 0.3, 0.2])
    if kind == "polygon":
        cs = m3d.CrossSection([_rounded_polygon(rng, scale)])
    elif kind == "rectangle":
        w, h = rng.uniform(0.4, 1.0, 2) * scale * 2
        cs = m3d.CrossSection.square((w, h), center=True)
    else:
        w, h = rng.uniform(0.4, 1.0, 2) * scale * 2
        cs = m3d.CrossSection.square((w, h), center=True)
        r = 0.499 * min(w, h)
        cs = cs.offset(-r, m3d.JoinType.Miter).offset(
            r, m3d.JoinType.Round, circular_segments=SEGMENTS
        )
    if kind != "stadium" and rng.random() < 0.35:  # fillet the vertical edges (tangent rounds)
        r = rng.uniform(0.05, 0.2) * scale
        cs = cs.offset(-r, m3d.JoinType.Miter).offset(
            r, m3d.JoinType.Round, circular_segments=SEGMENTS
        )
    return cs


def _profile(rng: np.random.Generator) -> np.ndarray:
    """A stepped shaft profile in (r, z), r >= 0, CCW; optional chamfered steps."""
    steps = int(rng.integers(1, 5))
    z = np.sort(rng.uniform(0, 1, steps - 1)) * rng.uniform(0.6, 1.6)
    z = np.concatenate(
        [[0.0], z, [z[-1] + rng.uniform(0.15, 0.6) if steps > 1 else rng.uniform(0.3, 1.5)]]
    )
    radii = rng.uniform(0.15, 0.6, steps)
    pts = [(0.0, z[0])]
    for i in range(steps):
        lo, hi = z[i], z[i + 1]
        r = radii[i]
        c = 0.0
        if rng.random() < 0.4:
            c = rng.uniform(0.1, 0.3) * min(hi - lo, r)
        pts += [(r - c, lo), (r, lo + c), (r, hi - c), (r - c, hi)] if c > 0 else [(r, lo), (r, hi)]
    pts.append((0.0, z[-1]))
    out = np.asarray(pts)
    keep = np.ones(len(out), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(out, axis=0), axis=1) > 1e-6
    return out[keep]


def _base(rng: np.random.Generator):
    import manifold3d as m3d

    M = m3d.Manifold
    kind = rng.choice(
        ["box", "cylinder", "cone", "extrusion", "revolution", "sphere-cut"],
        p=[0.25, 0.17, 0.08, 0.25, 0.18, 0.07],
    )
    if kind == "box":
        return M.cube(tuple(rng.uniform(0.3, 1.5, 3)), center=True)
    if kind == "cylinder":
        return M.cylinder(
            rng.uniform(0.2, 1.5), rng.uniform(0.2, 0.7), circular_segments=SEGMENTS, center=True
        )
    if kind == "cone":
        r0 = rng.uniform(0.3, 0.7)
        r1 = r0 * rng.uniform(0.0, 0.8) if rng.random() < 0.7 else 0.0
        return M.cylinder(rng.uniform(0.3, 1.2), r0, r1, circular_segments=SEGMENTS, center=True)
    if kind == "extrusion":
        cs = _cross_section(rng, rng.uniform(0.3, 0.7))
        h = rng.uniform(0.15, 1.2)
        return M.extrude(cs, h).translate((0, 0, -h / 2))
    if kind == "revolution":
        prof = _profile(rng)
        shape = M.revolve(m3d.CrossSection([prof]), circular_segments=SEGMENTS)
        return shape.translate((0, 0, -0.5 * prof[:, 1].max()))
    # a sphere cut flat by one or two planes (a dome or a lens-like disc)
    r = rng.uniform(0.4, 0.7)
    s = M.sphere(r, SEGMENTS).trim_by_plane((0, 0, 1), -rng.uniform(0, 0.6) * r)
    if rng.random() < 0.5:
        s = s.trim_by_plane((0, 0, -1), -rng.uniform(0.2, 0.8) * r)
    return s


def _bounds(shape) -> tuple[np.ndarray, np.ndarray]:
    b = np.asarray(shape.bounding_box(), dtype=np.float64)
    return b[:3], b[3:]


def _feature(rng: np.random.Generator, shape):
    """Apply one random machining feature on the +z side (or around z) of ``shape``."""
    import manifold3d as m3d

    M = m3d.Manifold
    lo, hi = _bounds(shape)
    ext = hi - lo
    centre = (lo + hi) / 2
    small = min(ext[0], ext[1])
    xy = centre[:2] + rng.uniform(-0.3, 0.3, 2) * ext[:2]
    kind = rng.choice(
        [
            "hole",
            "blind",
            "counterbore",
            "bolts",
            "boss",
            "slot",
            "pocket",
            "step",
            "chamfer",
            "chamfer",
            "groove",
            "dome",
        ],
    )
    through = ext[2] * 3 + 1
    if kind in ("hole", "blind", "counterbore"):
        r = rng.uniform(0.06, 0.2) * small
        if kind == "hole":
            return shape - M.cylinder(
                through, r, circular_segments=SEGMENTS, center=True
            ).translate((*xy, centre[2]))
        depth = rng.uniform(0.2, 0.7) * ext[2]
        cut = M.cylinder(
            depth + 1, r * (1.6 if kind == "counterbore" else 1.0), circular_segments=SEGMENTS
        )
        cut = cut.translate((*xy, hi[2] - depth))
        if kind == "counterbore":
            cut = cut + M.cylinder(through, r, circular_segments=SEGMENTS, center=True).translate(
                (*xy, centre[2])
            )
        return shape - cut
    if kind == "bolts":
        k = int(rng.integers(3, 9))
        ring = rng.uniform(0.2, 0.38) * small
        r = min(rng.uniform(0.03, 0.08) * small, 0.8 * ring * np.sin(np.pi / k))
        phase = rng.uniform(0, 2 * np.pi)
        cut = M.batch_boolean(
            [
                M.cylinder(through, r, circular_segments=SEGMENTS, center=True).translate(
                    (
                        centre[0] + ring * np.cos(phase + 2 * np.pi * i / k),
                        centre[1] + ring * np.sin(phase + 2 * np.pi * i / k),
                        centre[2],
                    )
                )
                for i in range(k)
            ],
            m3d.OpType.Add,
        )
        return shape - cut
    if kind == "boss":
        r = rng.uniform(0.08, 0.3) * small
        h = rng.uniform(0.1, 0.5) * max(ext[2], 0.3)
        top = r * rng.uniform(0.6, 1.0) if rng.random() < 0.3 else r
        boss = M.cylinder(h + 0.05 * ext[2], r, top, circular_segments=SEGMENTS).translate(
            (*centre[:2], hi[2] - 0.05 * ext[2])
        )
        return shape + boss
    if kind == "slot":
        w = rng.uniform(0.08, 0.3) * small
        depth = rng.uniform(0.15, 0.5) * ext[2]
        if rng.random() < 0.5:  # straight channel through the part
            cut = M.cube((ext[0] * 3, w, depth + 1), center=False).translate(
                (lo[0] - ext[0], xy[1] - w / 2, hi[2] - depth)
            )
        else:  # rounded slot
            length = rng.uniform(0.2, 0.6) * ext[0]
            cs = m3d.CrossSection.square((length + w, w), center=True)
            cs = cs.offset(-0.499 * w, m3d.JoinType.Miter).offset(
                0.499 * w, m3d.JoinType.Round, circular_segments=SEGMENTS
            )
            cut = (
                M.extrude(cs, depth + 1)
                .rotate((0, 0, rng.uniform(0, 180)))
                .translate((*xy, hi[2] - depth))
            )
        return shape - cut
    if kind == "pocket":
        w, d = rng.uniform(0.2, 0.5, 2) * ext[:2]
        depth = rng.uniform(0.1, 0.5) * ext[2]
        cs = m3d.CrossSection.square((w, d), center=True)
        if rng.random() < 0.5:
            r = 0.3 * min(w, d)
            cs = cs.offset(-r, m3d.JoinType.Miter).offset(
                r, m3d.JoinType.Round, circular_segments=SEGMENTS
            )
        return shape - M.extrude(cs, depth + 1).translate((*xy, hi[2] - depth))
    if kind == "step":
        depth = rng.uniform(0.15, 0.5) * ext[2]
        width = rng.uniform(0.2, 0.5) * ext[0]
        cut = M.cube((width + 1, ext[1] * 3, depth + 1)).translate(
            (hi[0] - width, lo[1] - ext[1], hi[2] - depth)
        )
        return shape - cut
    if kind == "chamfer":
        # cut an edge (two axes) or a corner (three axes) by a plane
        n = -rng.choice([-1.0, 1.0], 3) * (
            rng.uniform(0.5, 1.0, 3) * (np.arange(3) < rng.integers(2, 4))
        )
        n = n[rng.permutation(3)]
        n /= np.linalg.norm(n)
        corner = np.where(n < 0, hi, lo)
        corner = np.where(n == 0, centre, corner)
        depth = rng.uniform(0.05, 0.25) * ext.min()
        return shape.trim_by_plane(tuple(n), float(n @ corner + depth))
    if kind == "groove":
        # a torus ring cut into (or added around) the part, coaxial with z
        R = rng.uniform(0.3, 0.5) * small
        r = rng.uniform(0.04, 0.12) * small
        z = centre[2] + rng.uniform(-0.35, 0.35) * ext[2]
        ring = M.revolve(
            m3d.CrossSection.circle(r, SEGMENTS).translate((R, 0)), circular_segments=SEGMENTS
        )
        ring = ring.translate((*centre[:2], z))
        return shape - ring if rng.random() < 0.6 else shape + ring
    # dome: a sphere cap on top
    r = rng.uniform(0.15, 0.4) * small
    return shape + M.sphere(r, SEGMENTS).translate((*xy, hi[2] - rng.uniform(0.2, 0.8) * r))


def _smooth_shape(rng: np.random.Generator):
    import manifold3d as m3d

    M = m3d.Manifold
    kind = rng.choice(["sphere", "ellipsoid", "torus", "capsule"])
    if kind == "sphere":
        return M.sphere(rng.uniform(0.3, 1.0), SEGMENTS)
    if kind == "ellipsoid":
        return M.sphere(0.5, 2 * SEGMENTS).scale(
            tuple(rng.uniform(0.5, 1.5, 3))
        )  # stretched: finer
    if kind == "torus":
        r = rng.uniform(0.1, 0.4)
        return M.revolve(
            m3d.CrossSection.circle(r, SEGMENTS).translate((r + rng.uniform(0.1, 0.6), 0)),
            circular_segments=SEGMENTS,
        )
    # capsule: a revolved profile of two quarter circles joined by a straight line (tangent)
    r, half = rng.uniform(0.15, 0.5), rng.uniform(0.1, 0.8)
    t = np.linspace(0, np.pi / 2, SEGMENTS // 4 + 1)
    top = np.stack([r * np.cos(t), half + r * np.sin(t)], axis=1)
    bottom = np.stack([r * np.sin(t), -half - r * np.cos(t)], axis=1)
    prof = np.concatenate([bottom, top])
    return M.revolve(m3d.CrossSection([prof]), circular_segments=SEGMENTS)


def _to_trimesh(shape) -> trimesh.Trimesh:
    mesh = shape.to_mesh()
    vertices = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    out = trimesh.Trimesh(vertices, faces, process=True)
    out.merge_vertices()
    out.remove_unreferenced_vertices()
    return out


def _build(rng: np.random.Generator):
    import manifold3d as m3d

    if rng.random() < 0.08:
        return _smooth_shape(rng)
    shape = _base(rng)
    if rng.random() < 0.25:  # a second primitive unioned or subtracted
        other = (
            _base(rng)
            .rotate(tuple(rng.choice([0, 90], 3)))
            .translate(tuple(rng.uniform(-0.3, 0.3, 3)))
        )
        combined = shape + other if rng.random() < 0.7 else shape - other
        if len(combined.decompose()) == 1 and combined.volume() > 0.3 * shape.volume():
            shape = combined
    for _ in range(int(rng.integers(1, 6))):
        if rng.random() < 0.6:  # work on another face next
            shape = shape.rotate(tuple(rng.choice([0, 90, 180, 270], 3)))
        candidate = _feature(rng, shape)
        if candidate.status() != m3d.Error.NoError or candidate.is_empty():
            continue
        if len(candidate.decompose()) != 1 or candidate.volume() < 0.25 * shape.volume():
            continue
        shape = candidate
    return shape


def _normalise(mesh: trimesh.Trimesh, rotation: np.ndarray) -> trimesh.Trimesh:
    vertices = mesh.vertices @ rotation.T
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    vertices = (vertices - (lo + hi) / 2) / np.linalg.norm(hi - lo)
    return trimesh.Trimesh(vertices, mesh.faces, process=False)


def make_mesh(
    seed: int, *, variant: int = 0, max_tries: int = 20
) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Build one random CAD-like shape, normalised to bounding-box diagonal 1 (runs manifold3d
    in this process: use ``make_cloud`` or ``generate_clouds`` where a crash must be survived).

    Parameters
    ----------
    seed : int
        Shape seed; the same seed (and variant) always gives the same mesh.
    variant : int
        Alternative shape for the same seed (used to retry a seed that crashed).
    max_tries : int
        Degenerate results are rejected and redrawn up to this many times.

    Returns
    -------
    mesh : trimesh.Trimesh
        Watertight, merged, centred at the origin, bbox diagonal 1.
    sharp_segments : (k, 2, 3) float64
        Its edges with dihedral angle > 30°.
    """
    for attempt in range(max_tries):
        rng = np.random.default_rng([int(seed), int(variant), attempt, 0x5EED])
        try:
            shape = _build(rng)
        except Exception:  # noqa: BLE001 - manifold3d raises various errors on degenerate input
            continue
        if shape.is_empty() or shape.volume() <= 1e-6:
            continue
        mesh = _to_trimesh(shape)
        if (
            len(mesh.faces) < 8
            or len(mesh.faces) > 600_000
            or not mesh.is_watertight
            or not mesh.is_winding_consistent
        ):
            continue
        mesh = _normalise(mesh, Rotation.random(random_state=rng).as_matrix())
        if mesh.area <= 0 or not np.isfinite(mesh.vertices).all():
            continue
        return mesh, mesh_sharp_segments(mesh)
    raise ShapeError(f"no valid shape for seed {seed} variant {variant} after {max_tries} tries")


# --------------------------------------------------------------------------- sampling


def _sample_surface(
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


def _resolve_n(n_points, seed: int) -> int:
    if isinstance(n_points, (tuple, list)):
        low, high = (int(v) for v in n_points)
        return int(np.random.default_rng([int(seed), 3]).integers(low, high + 1))
    return int(n_points)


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
        simulated scan (``mslcore.training.scan.scan_cloud`` with its default options; ``stray`` set).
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
        points, faces = _sample_surface(mesh, n_points, rng)
    elif sampling == "blue":
        radius = 0.75 * spacing
        while True:
            candidates, cand_faces = _sample_surface(mesh, 4 * n_points, rng)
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
            cand, cand_faces = _sample_surface(mesh, 4 * n_points, rng)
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


# --------------------------------------------------------------------------- crash-safe generation


def _cloud_name(seed: int, variant: int, sampling: str, noise: float) -> str:
    tag = f"{seed:06d}" + (f"r{variant}" if variant else "")
    return f"shape-{tag}-{sampling}-n{noise:g}"


def _cloud_job(
    seed: int, variant: int, n_points, sampling: str, noise: float, fault_hook
) -> LabeledCloud:
    """Child-process unit of work: one shape, one cloud."""
    if fault_hook is not None:
        fault_hook(seed, variant)
    mesh, segments = make_mesh(seed, variant=variant)
    n = _resolve_n(n_points, seed)
    return sample_cloud(
        mesh,
        segments,
        n,
        sampling=sampling,
        noise=noise,
        seed=seed,
        name=_cloud_name(seed, variant, sampling, noise),
    )


def _context():
    if sys.platform.startswith("linux") and "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(
            [
                "numpy",
                "scipy.spatial",
                "trimesh",
                "manifold3d",
                "mslcore.training.synthetic",
                "mslcore.training.scan",
            ]
        )
        return ctx
    return mp.get_context("spawn")


def _kill(pool: cf.ProcessPoolExecutor) -> None:
    """Terminate the children of a pool (a hung shape); the pool then reports itself broken."""
    for process in list(getattr(pool, "_processes", {}).values()):
        process.terminate()


def _run_isolated(job: tuple, max_attempts: int, timeout_s: float | None) -> LabeledCloud:
    """Run one job alone in a fresh child, moving to the next shape variant after each failure."""
    seed, variant = job[0], job[1]
    error: BaseException | None = None
    for v in range(variant, variant + max_attempts):
        with cf.ProcessPoolExecutor(1, mp_context=_context()) as pool:
            try:
                return pool.submit(_cloud_job, seed, v, *job[2:]).result(timeout=timeout_s)
            except cf.TimeoutError as exc:
                _kill(pool)
                error = exc
            except (BrokenProcessPool, ShapeError) as exc:
                error = exc
    raise ShapeError(f"seed {seed}: every shape variant failed ({error!r})")


def generate_clouds(
    seeds: Iterable[int],
    *,
    n_points: int | tuple[int, int] = 20_000,
    sampling: str = "uniform",
    noise: float = 0.0,
    workers: int = 2,
    max_attempts: int = 4,
    skip_failed: bool = False,
    timeout_s: float | None = 300.0,
    fault_hook: Callable[[int, int], None] | None = None,
) -> Iterator[LabeledCloud]:
    """Generate labeled clouds in child processes, in seed order, surviving crashes.

    A child that dies (e.g. manifold3d segfaults) breaks the pool: the jobs then in flight are
    rerun one at a time in fresh children, and a seed that crashes again moves to its next shape
    variant (name suffix ``r1``, ``r2`` ...), deterministically.

    Children are started with ``forkserver`` (``spawn`` off Linux), so a calling script needs the
    usual ``if __name__ == "__main__":`` guard.

    Parameters
    ----------
    seeds : iterable of int
        Shape seeds, consumed lazily.
    n_points : int or (int, int)
        Points per cloud, or a range drawn per seed.
    sampling, noise
        As in ``sample_cloud``.
    workers : int
        Child processes.
    max_attempts : int
        Shape variants tried per seed before giving up.
    skip_failed : bool
        Skip (with a warning) a seed whose every variant failed, instead of raising ``ShapeError``.
    timeout_s : float or None
        A shape not done this long after it is waited for counts as crashed (its child is killed).
    fault_hook : callable (seed, variant) -> None, optional
        Called in the child before building (a test hook, e.g. to crash it); must be picklable.

    Yields
    ------
    LabeledCloud
    """
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {SAMPLINGS}, got {sampling!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    seed_iter = iter(seeds)
    window = 2 * workers
    queue: list[tuple] = []  # jobs in order: (seed, variant, n_points, sampling, noise, hook)
    futures: list[cf.Future | LabeledCloud | None] = []
    pool = cf.ProcessPoolExecutor(workers, mp_context=_context())
    try:
        exhausted = False
        while True:
            while not exhausted and len(futures) < window:
                try:
                    seed = int(next(seed_iter))
                except StopIteration:
                    exhausted = True
                    break
                job = (seed, 0, n_points, sampling, noise, fault_hook)
                queue.append(job)
                futures.append(pool.submit(_cloud_job, *job))
            if not futures:
                return
            head = futures[0]
            if isinstance(head, cf.Future):
                try:
                    try:
                        head = head.result(timeout=timeout_s)
                    except cf.TimeoutError:
                        _kill(pool)
                        raise BrokenProcessPool("a shape timed out") from None
                except (BrokenProcessPool, ShapeError):
                    pool.shutdown(wait=True, cancel_futures=True)
                    # rerun every unfinished job alone: only then is a crash attributable
                    for i, item in enumerate(futures):
                        if isinstance(item, cf.Future):
                            done_ok = (
                                item.done() and not item.cancelled() and item.exception() is None
                            )
                            if done_ok:
                                futures[i] = item.result()
                                continue
                            try:
                                futures[i] = _run_isolated(queue[i], max_attempts, timeout_s)
                            except ShapeError as exc:
                                if not skip_failed:
                                    raise
                                warnings.warn(f"skipped: {exc}", RuntimeWarning, stacklevel=2)
                                futures[i] = None
                    pool = cf.ProcessPoolExecutor(workers, mp_context=_context())
                    head = futures[0]
            futures.pop(0)
            queue.pop(0)
            if head is not None:
                yield head
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def make_cloud(
    seed: int,
    *,
    n_points: int | tuple[int, int] = 20_000,
    sampling: str = "uniform",
    noise: float = 0.0,
    timeout_s: float | None = 300.0,
    fault_hook: Callable[[int, int], None] | None = None,
) -> LabeledCloud:
    """One labeled cloud of shape ``seed``, built in a child process (crash-safe).

    Parameters
    ----------
    seed : int
        Shape and sampling seed.
    n_points, sampling, noise, timeout_s, fault_hook
        As in ``generate_clouds``.

    Returns
    -------
    LabeledCloud
    """
    return next(
        generate_clouds(
            [seed],
            n_points=n_points,
            sampling=sampling,
            noise=noise,
            workers=1,
            timeout_s=timeout_s,
            fault_hook=fault_hook,
        )
    )


def test_set(name: str, *, n_shapes: int | None = None, workers: int = 2) -> Iterator[LabeledCloud]:
    """The clouds of one BENCHMARK.md test set (see ``TEST_SETS``).

    Parameters
    ----------
    name : str
        A key of ``TEST_SETS``.
    n_shapes : int, optional
        Only the first ``n_shapes`` shapes.
    workers : int
        Child processes.

    Yields
    ------
    LabeledCloud
    """
    if name not in TEST_SETS:
        raise ValueError(f"unknown test set {name!r}; expected one of {sorted(TEST_SETS)}")
    spec = TEST_SETS[name]
    seeds = list(spec["seeds"])[:n_shapes]
    yield from generate_clouds(
        seeds,
        n_points=spec["n_points"],
        sampling=spec["sampling"],
        noise=spec["noise"],
        workers=workers,
    )


test_set.__test__ = False  # not a pytest test


__all__ = [
    "LabeledCloud",
    "ShapeError",
    "TEST_SETS",
    "TRAINING_SEEDS",
    "VALIDATION_SEEDS",
    "generate_clouds",
    "make_cloud",
    "make_mesh",
    "mesh_sharp_segments",
    "sample_cloud",
    "sharp_labels",
    "test_set",
]
