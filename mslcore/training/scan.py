"""Scanner simulation: a labeled cloud as a few range-sensor views of a mesh would give it.

Each sensor sees the part through a grid of jittered rays (one per pixel, the same angular
resolution for every sensor); a ray's point is its *first* hit on the mesh, found exactly by
rasterising the triangles into the view's depth buffer (perspective projection keeps triangles
triangles, and each covered pixel's depth is its ray's intersection with the face's plane). So
occlusion is exact, and the density falls off with distance and grazing angle as a real sensor's
does (footprint of a ray ``∝ d² / cos``), and falls further by a return probability ``cos^p``.
On top of that: range noise along each ray with σ growing with distance, a few unscanned patches
(holes), stray points in free space (isolated, and small floating clusters), and one view moved
rigidly by a fraction of the spacing (misregistration).

Ground truth is the generator's as everywhere (BENCHMARK.md): labels come from each point's
*clean* surface position (the ray's exact hit), ``h = sqrt(area / n)`` over the whole mesh area;
a stray point is labeled not sharp, is its own clean position, and is flagged in ``stray``.

Lengths in ``ScanOptions`` are in bounding-box diagonals of the mesh (1 for ``make_mesh``) or, where
said, in spacings ``h``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import trimesh
from numba import njit, prange
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mslcore.training.labels import LabeledCloud, sharp_labels
from mslcore.training.sampling import sample_surface

__all__ = ["Scan", "ScanOptions", "distance_to_mesh", "scan_cloud", "simulate_scan"]

_SURPLUS = 1.15  # render this many times the points needed, then subsample the union
_MAX_PASSES = 6
_MAX_STRAY_ROUNDS = 40


@dataclass(frozen=True)
class ScanOptions:
    """How ``simulate_scan`` scans (ranges are drawn per cloud, uniformly, from ``seed``).

    Attributes
    ----------
    views : (int, int)
        Number of sensors, inclusive range (default 3–5). Sensors stand around the part at
        evenly spread azimuths (jittered) and elevations in ``elevation_deg`` of a random frame,
        each looking at the part's centre (jittered by 3 % of the diagonal).
    distance : (float, float)
        Sensor distance from the part's centre, diagonals (default 1.5–3).
    elevation_deg : (float, float)
        Elevation of the sensors above the ring plane of the random frame, degrees.
    range_noise : (float, float)
        ``(a, b)``: each point moves along its ray by a Gaussian of σ = a + b · distance
        (diagonals). The defaults, 0.0004 + 0.0005 d, give σ ≈ 0.1–0.2 % of the diagonal over
        the sensor distances (0.09 % to 0.22 % from the nearest to the farthest points).
    grazing_power : float
        A ray's return is kept with probability ``cos(incidence) ** grazing_power``, on top of the
        ``cos / d²`` density of the ray grid itself.
    holes : (int, int)
        Number of unscanned patches, inclusive range (default 1–3).
    hole_radius : (float, float)
        Their radius, diagonals: every point within it of a patch centre (a surface point) is lost.
    stray_fraction : float
        Share of the cloud's points that are stray (default 0.5 %).
    cluster_share : float
        Share of the stray points in small floating clusters; the rest are isolated.
    cluster_size : (int, int)
        Points per cluster, inclusive range.
    stray_min_distance : float
        No stray point lies closer than this to the surface, spacings ``h`` (default 4).
    stray_margin : float
        Isolated stray points lie in the part's bounding sphere grown by this, diagonals, in front
        of the surface as a sensor sees it (free space: dust, multipath returns).
    cluster_offset : (float, float)
        A cluster's centre stands this far in front of the surface point its ray hits, spacings
        (its points within ``cluster_spread`` h of the centre).
    cluster_spread : float
        Cluster radius, spacings.
    misregistration : (float, float)
        One view is moved rigidly: translated by this fraction of ``h`` in a random direction and
        turned about its centroid by an angle that moves its farthest point by half as much again.
    """

    views: tuple[int, int] = (3, 5)
    distance: tuple[float, float] = (1.5, 3.0)
    elevation_deg: tuple[float, float] = (-30.0, 60.0)
    range_noise: tuple[float, float] = (0.0004, 0.0005)
    grazing_power: float = 1.0
    holes: tuple[int, int] = (1, 3)
    hole_radius: tuple[float, float] = (0.02, 0.05)
    stray_fraction: float = 0.005
    cluster_share: float = 0.5
    cluster_size: tuple[int, int] = (3, 8)
    stray_min_distance: float = 4.0
    stray_margin: float = 0.1
    cluster_offset: tuple[float, float] = (6.0, 15.0)
    cluster_spread: float = 0.75
    misregistration: tuple[float, float] = (0.3, 0.5)

    def __post_init__(self) -> None:
        def pair(name: str, low: float) -> None:
            a, b = getattr(self, name)
            if not (np.isfinite(a) and np.isfinite(b) and low <= a <= b):
                raise ValueError(
                    f"{name} must be a range low <= high with low >= {low}, got {(a, b)}"
                )

        for name in ("views", "holes", "cluster_size"):
            if any(int(v) != v for v in getattr(self, name)):
                raise ValueError(f"{name} must be integers, got {getattr(self, name)}")
        pair("views", 1)
        pair("holes", 0)
        pair("cluster_size", 1)
        pair("distance", 0.75)  # the sensor stays outside the part's bounding sphere
        pair("elevation_deg", -90.0)
        if self.elevation_deg[1] > 90.0:
            raise ValueError(f"elevation_deg must lie in [-90, 90], got {self.elevation_deg}")
        pair("range_noise", 0.0)
        pair("hole_radius", 0.0)
        pair("misregistration", 0.0)
        pair("cluster_offset", 0.0)
        for name in ("grazing_power", "stray_min_distance", "stray_margin", "cluster_spread"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        if not 0.0 <= self.stray_fraction < 0.5:
            raise ValueError(f"stray_fraction must lie in [0, 0.5), got {self.stray_fraction}")
        if not 0.0 <= self.cluster_share <= 1.0:
            raise ValueError(f"cluster_share must lie in [0, 1], got {self.cluster_share}")
        if self.cluster_offset[0] < self.stray_min_distance + 2 * self.cluster_spread:
            raise ValueError(
                "cluster_offset must start at stray_min_distance + 2 cluster_spread or beyond, got "
                f"{self.cluster_offset[0]} < {self.stray_min_distance + 2 * self.cluster_spread}"
            )


class Scan(NamedTuple):
    """What ``simulate_scan`` answers.

    Attributes
    ----------
    cloud : LabeledCloud
        The scan; ``cloud.stray`` (n,) bool flags the stray points.
    view : (n,) int64
        The view each point comes from (stray points too: the view whose ray made them).
    sensors : (v, 3) float64
        The sensor positions.
    moved_view : int
        The misregistered view (-1 with a single view).
    motion : (4, 4) float64
        The rigid motion applied to that view's points (homogeneous; identity with one view).
    """

    cloud: LabeledCloud
    view: np.ndarray
    sensors: np.ndarray
    moved_view: int
    motion: np.ndarray


class _Camera(NamedTuple):
    sensor: np.ndarray  # (3,)
    forward: np.ndarray  # (3,) unit, towards the part
    right: np.ndarray
    up: np.ndarray
    tan_half: float  # the image spans [-tan_half, tan_half]^2 in tangent coordinates


class _Render(NamedTuple):
    """The hits of one view: clean positions, faces, unit ray directions, ray lengths."""

    points: np.ndarray
    faces: np.ndarray
    directions: np.ndarray
    lengths: np.ndarray
    depth: np.ndarray  # (w, w) first-hit depth along the forward axis (inf: no hit)
    rays: np.ndarray  # (w, w, 3) unnormalised ray directions (forward component 1)


def scan_cloud(
    mesh: trimesh.Trimesh,
    sharp_segments: np.ndarray,
    n_points: int,
    *,
    seed: int = 0,
    options: ScanOptions | None = None,
    name: str | None = None,
) -> LabeledCloud:
    """A simulated multi-view scan of a mesh as a labeled cloud (``simulate_scan(...).cloud``)."""
    return simulate_scan(
        mesh, sharp_segments, n_points, seed=seed, options=options, name=name
    ).cloud


def simulate_scan(
    mesh: trimesh.Trimesh,
    sharp_segments: np.ndarray,
    n_points: int,
    *,
    seed: int = 0,
    options: ScanOptions | None = None,
    name: str | None = None,
) -> Scan:
    """Scan a mesh from a few sensors: occlusion, range noise, holes, stray points, one view
    misregistered; labels from the clean surface.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        A closed, consistently wound mesh (outward normals), e.g. from ``make_mesh``.
    sharp_segments : (k, 2, 3) float
        Its sharp curves (``mesh_sharp_segments``).
    n_points : int
        Points of the cloud (exact), stray points included; at least 16.
    seed : int
        Everything random is drawn from it: the same seed gives the same scan.
    options : ScanOptions, optional
        Sensor and artefact settings (default ``ScanOptions()``).
    name : str, optional
        Cloud name (default ``"mesh-{seed}-scan"``).

    Returns
    -------
    Scan
        ``cloud`` (``points`` (n, 3) measured, ``clean_points`` (n, 3) the exact hits, or the
        stray point itself, ``normals`` (n, 3) face normals, zero for stray points, ``labels``
        (n,) bool, ``stray`` (n,) bool), ``view`` (n,), ``sensors`` (v, 3), ``moved_view``,
        ``motion`` (4, 4).
    """
    options = ScanOptions() if options is None else options
    if not isinstance(options, ScanOptions):
        raise TypeError(f"options must be a ScanOptions, got {type(options).__name__}")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("mesh must be a trimesh.Trimesh with faces")
    if int(n_points) != n_points or n_points < 16:
        raise ValueError(f"n_points must be an integer >= 16, got {n_points!r}")
    n_points = int(n_points)
    segments = np.asarray(sharp_segments, dtype=np.float64).reshape(-1, 2, 3)
    vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    if not np.isfinite(vertices).all():
        raise ValueError("mesh vertices must be finite")
    area = float(mesh.area)
    if not area > 0:
        raise ValueError("mesh has no surface area")
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    diagonal = float(np.linalg.norm(hi - lo))
    spacing = float(np.sqrt(area / n_points))
    face_normals = np.asarray(mesh.face_normals, dtype=np.float64)

    rng = np.random.default_rng([int(seed), 0x5CA9])
    n_stray = int(round(options.stray_fraction * n_points))
    n_surface = n_points - n_stray
    cameras, centre, radius = _cameras(vertices, (lo + hi) / 2, diagonal, options, rng)
    hole_centres, hole_radii = _holes(mesh, diagonal, options, rng)

    # render until the union of the views' kept returns holds the surface points needed
    renders: list[_Render] = []
    keep: list[np.ndarray] = []
    pitch = _initial_pitch(cameras, radius, n_surface)
    for attempt in range(_MAX_PASSES):
        pass_rng = np.random.default_rng([int(seed), 0x5CA9, 1, attempt])
        renders = [_render(vertices, faces, face_normals, cam, pitch, pass_rng) for cam in cameras]
        keep = [
            _returns(r, face_normals, cam, hole_centres, hole_radii, options, pass_rng)
            for r, cam in zip(renders, cameras)
        ]
        have = sum(int(k.sum()) for k in keep)
        if have >= n_surface:
            break
        # the count goes as pitch^-2; aim above the need so that the next pass is the last
        pitch *= float(np.sqrt(max(have, 1) / (_SURPLUS * n_surface)))
        pitch *= 0.98
    else:
        raise RuntimeError(
            f"the scan found {have} surface points, fewer than the {n_surface} needed"
        )

    view = np.concatenate([np.full(int(k.sum()), i, dtype=np.int64) for i, k in enumerate(keep)])
    clean = np.concatenate([r.points[k] for r, k in zip(renders, keep)])
    face = np.concatenate([r.faces[k] for r, k in zip(renders, keep)])
    direction = np.concatenate([r.directions[k] for r, k in zip(renders, keep)])
    length = np.concatenate([r.lengths[k] for r, k in zip(renders, keep)])
    pick = np.sort(
        np.random.default_rng([int(seed), 0x5CA9, 4]).choice(len(clean), n_surface, replace=False)
    )
    view, clean, face, direction, length = (a[pick] for a in (view, clean, face, direction, length))

    noise_rng = np.random.default_rng([int(seed), 0x5CA9, 3])
    a, b = options.range_noise
    sigma = (a + b * length / diagonal) * diagonal
    measured = clean + (sigma * noise_rng.standard_normal(len(clean)))[:, None] * direction

    moved, motion = -1, np.eye(4)
    if len(cameras) > 1:
        moved = int(rng.integers(len(cameras)))
        motion = _misregistration(measured[view == moved], spacing, options, rng)
        mine = view == moved
        measured[mine] = measured[mine] @ motion[:3, :3].T + motion[:3, 3]

    stray_points, stray_view = _stray_points(
        n_stray,
        renders,
        cameras,
        vertices[faces],
        centre,
        radius,
        diagonal,
        spacing,
        clean,
        options,
        np.random.default_rng([int(seed), 0x5CA9, 2]),
    )
    n_total = n_surface + n_stray
    order = np.random.default_rng([int(seed), 0x5CA9, 5]).permutation(n_total)
    points = np.concatenate([measured, stray_points])[order]
    clean_points = np.concatenate([clean, stray_points])[order]
    normals = np.concatenate(
        [face_normals[face].astype(np.float32), np.zeros((n_stray, 3), np.float32)]
    )[order]
    stray = np.concatenate([np.zeros(n_surface, bool), np.ones(n_stray, bool)])[order]
    labels = sharp_labels(clean_points, segments, spacing)
    labels[stray] = False
    cloud = LabeledCloud(
        points=points,
        clean_points=clean_points,
        normals=normals,
        labels=labels,
        spacing=spacing,
        sharp_segments=segments,
        name=f"mesh-{seed}-scan" if name is None else name,
        stray=stray,
    )
    views = np.concatenate([view, stray_view])[order]
    sensors = np.array([c.sensor for c in cameras])
    return Scan(cloud, views, sensors, moved, motion)


# --------------------------------------------------------------------------- sensors


def _cameras(
    vertices: np.ndarray,
    centre: np.ndarray,
    diagonal: float,
    options: ScanOptions,
    rng: np.random.Generator,
) -> tuple[list[_Camera], np.ndarray, float]:
    """The sensors around the part, the part's centre and bounding radius about it."""
    count = int(rng.integers(options.views[0], options.views[1] + 1))
    frame = Rotation.random(random_state=rng).as_matrix()
    radius = float(np.linalg.norm(vertices - centre, axis=1).max())
    azimuth = 2 * np.pi * (np.arange(count) + rng.uniform(-0.3, 0.3, count)) / count
    azimuth += rng.uniform(0, 2 * np.pi)
    elevation = np.radians(rng.uniform(*options.elevation_deg, count))
    distance = rng.uniform(*options.distance, count) * diagonal
    cameras = []
    for phi, theta, d in zip(azimuth, elevation, distance):
        direction = frame @ [
            np.cos(theta) * np.cos(phi),
            np.cos(theta) * np.sin(phi),
            np.sin(theta),
        ]
        target = centre + rng.uniform(-0.03, 0.03, 3) * diagonal
        sensor = centre + d * direction
        forward = target - sensor
        forward /= np.linalg.norm(forward)
        helper = np.eye(3)[int(np.argmin(np.abs(forward)))]
        right = np.cross(forward, helper)
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        # the part's bounding sphere as seen from the sensor, plus a margin
        reach = np.linalg.norm(sensor - centre)
        half = np.arcsin(min(radius / reach, 0.999)) + np.arccos(
            np.clip(forward @ (centre - sensor) / reach, -1, 1)
        )
        cameras.append(_Camera(sensor, forward, right, up, float(np.tan(min(half * 1.02, 1.5)))))
    return cameras, centre, radius


def _initial_pitch(cameras: list[_Camera], radius: float, n: int) -> float:
    """A first angular pitch: the parts' discs as seen from the sensors, half covered, hold n
    returns in all."""
    disc = sum(np.pi * (radius / np.linalg.norm(c.sensor)) ** 2 for c in cameras)
    return float(np.sqrt(0.3 * disc / (_SURPLUS * n)))


def _holes(
    mesh: trimesh.Trimesh, diagonal: float, options: ScanOptions, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    count = int(rng.integers(options.holes[0], options.holes[1] + 1))
    centres, _ = sample_surface(mesh, count, rng) if count else (np.zeros((0, 3)), None)
    return centres, rng.uniform(*options.hole_radius, count) * diagonal


def _render(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_normals: np.ndarray,
    camera: _Camera,
    pitch: float,
    rng: np.random.Generator,
) -> _Render:
    """First hits of the view's jittered pixel rays."""
    width = max(int(np.ceil(2 * camera.tan_half / pitch)), 2)
    jitter = rng.uniform(size=(2, width, width))
    depth, face = _rasterise(
        vertices,
        faces,
        camera.sensor,
        camera.forward,
        camera.right,
        camera.up,
        camera.tan_half,
        pitch,
        jitter[0],
        jitter[1],
    )
    index = np.arange(width)
    a = -camera.tan_half + (index[:, None] + jitter[0]) * pitch  # (w, w): pixel (i, j)
    b = -camera.tan_half + (index[None, :] + jitter[1]) * pitch
    rays = camera.forward + a[..., None] * camera.right + b[..., None] * camera.up
    hit = face >= 0
    ray = rays[hit]
    points = camera.sensor + depth[hit][:, None] * ray
    norms = np.linalg.norm(ray, axis=1)
    return _Render(points, face[hit], ray / norms[:, None], depth[hit] * norms, depth, rays)


def _returns(
    render: _Render,
    face_normals: np.ndarray,
    camera: _Camera,
    hole_centres: np.ndarray,
    hole_radii: np.ndarray,
    options: ScanOptions,
    rng: np.random.Generator,
) -> np.ndarray:
    """Which hits of a view come back: front-facing, drawn by cos^p, outside the holes."""
    cos = -np.einsum("ij,ij->i", render.directions, face_normals[render.faces])
    keep = cos > 0
    if options.grazing_power > 0:
        keep &= rng.uniform(size=len(cos)) < np.clip(cos, 0, 1) ** options.grazing_power
    if len(hole_centres):
        tree = cKDTree(render.points)
        for c, r in zip(hole_centres, hole_radii):
            keep[tree.query_ball_point(c, r)] = False
    return keep


def _misregistration(
    points: np.ndarray, spacing: float, options: ScanOptions, rng: np.random.Generator
) -> np.ndarray:
    """A rigid motion (4, 4): a shift of f h and a turn about the view's centroid moving its
    farthest point by f h / 2."""
    shift = rng.uniform(*options.misregistration) * spacing
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    centroid = points.mean(axis=0) if len(points) else np.zeros(3)
    reach = float(np.linalg.norm(points - centroid, axis=1).max()) if len(points) else 1.0
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    turn = Rotation.from_rotvec(axis * 0.5 * shift / max(reach, 1e-12)).as_matrix()
    motion = np.eye(4)
    motion[:3, :3] = turn
    motion[:3, 3] = centroid - turn @ centroid + shift * direction
    return motion


# --------------------------------------------------------------------------- stray points


def _stray_points(
    count: int,
    renders: list[_Render],
    cameras: list[_Camera],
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
        raise RuntimeError(f"could not place {need} stray clusters in free space")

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
        raise RuntimeError(f"could not place {need} isolated stray points in free space")
    return np.concatenate(chunks), np.concatenate(views)


def _random_rays(
    renders: list[_Render], count: int, rng: np.random.Generator, *, hits_only: bool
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


# --------------------------------------------------------------------------- kernels


@njit(cache=True)
def _rasterise(vertices, faces, sensor, forward, right, up, tan_half, pitch, jx, jy):
    """Depth along ``forward`` of the first hit of every pixel's ray, and the face hit (-1: none).

    Pixel (i, j) shoots the ray ``forward + a right + b up`` with ``a = -tan_half + (i + jx) pitch``
    (``b`` alike with j, jy); a face covers the pixel when its projection holds (a, b), and the
    depth is the ray's intersection with the face's plane.
    """
    width = jx.shape[0]
    depth = np.full((width, width), np.inf)
    face = np.full((width, width), -1, dtype=np.int64)
    xs = np.empty(3)
    ys = np.empty(3)
    for k in range(len(faces)):
        behind = False
        for c in range(3):
            v = vertices[faces[k, c]]
            dx, dy, dz = v[0] - sensor[0], v[1] - sensor[1], v[2] - sensor[2]
            z = dx * forward[0] + dy * forward[1] + dz * forward[2]
            if z <= 1e-12:
                behind = True
                break
            xs[c] = ((dx * right[0] + dy * right[1] + dz * right[2]) / z + tan_half) / pitch
            ys[c] = ((dx * up[0] + dy * up[1] + dz * up[2]) / z + tan_half) / pitch
        if behind:
            continue
        area = (xs[1] - xs[0]) * (ys[2] - ys[0]) - (xs[2] - xs[0]) * (ys[1] - ys[0])
        if area == 0.0:
            continue  # edge-on
        i0 = max(int(np.floor(min(xs[0], xs[1], xs[2]))) - 1, 0)
        i1 = min(int(np.floor(max(xs[0], xs[1], xs[2]))) + 1, width - 1)
        j0 = max(int(np.floor(min(ys[0], ys[1], ys[2]))) - 1, 0)
        j1 = min(int(np.floor(max(ys[0], ys[1], ys[2]))) + 1, width - 1)
        if i0 > i1 or j0 > j1:
            continue
        a = vertices[faces[k, 0]]
        b = vertices[faces[k, 1]]
        c3 = vertices[faces[k, 2]]
        e1x, e1y, e1z = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        e2x, e2y, e2z = c3[0] - a[0], c3[1] - a[1], c3[2] - a[2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        plane = (a[0] - sensor[0]) * nx + (a[1] - sensor[1]) * ny + (a[2] - sensor[2]) * nz
        inverse = 1.0 / area
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                px = i + jx[i, j]
                py = j + jy[i, j]
                w0 = ((xs[1] - px) * (ys[2] - py) - (xs[2] - px) * (ys[1] - py)) * inverse
                w1 = ((xs[2] - px) * (ys[0] - py) - (xs[0] - px) * (ys[2] - py)) * inverse
                w2 = 1.0 - w0 - w1
                if w0 < 0.0 or w1 < 0.0 or w2 < 0.0:
                    continue
                ra = -tan_half + px * pitch
                rb = -tan_half + py * pitch
                rx = forward[0] + ra * right[0] + rb * up[0]
                ry = forward[1] + ra * right[1] + rb * up[1]
                rz = forward[2] + ra * right[2] + rb * up[2]
                denom = rx * nx + ry * ny + rz * nz
                if denom == 0.0:
                    continue
                t = plane / denom
                if 0.0 < t < depth[i, j]:
                    depth[i, j] = t
                    face[i, j] = k
    return depth, face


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
