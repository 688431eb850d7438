"""Random CAD-like shapes: CSG (manifold3d) of boxes, cylinders, cones, spheres, tori,
extrusions of random (optionally rounded) polygons and revolutions of random profiles, with
drilled holes, bosses, slots, pockets, chamfers, steps and grooves, randomly proportioned and
rotated; a few are smooth only (sphere, ellipsoid, torus, capsule).

Curved surfaces use 96 segments per circle, so their own facet edges stay far below the 30°
sharpness threshold. manifold3d can crash the process on degenerate input: ``make_mesh`` runs it
in the calling process, ``mslcore.training.synthetic`` in children that may die.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from mslcore.training.labels import mesh_sharp_segments

SEGMENTS = 96
"""Segments per full circle of every curved primitive."""


class ShapeError(RuntimeError):
    """A shape could not be built (even after retries)."""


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
        except (TypeError, AttributeError):
            # a call this module makes wrongly (a manifold3d API it does not know, see the pin in
            # pyproject.toml), not a degenerate draw: redrawing would silently change the shapes
            raise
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
