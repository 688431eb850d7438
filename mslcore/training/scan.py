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

Ground truth is the generator's as everywhere (BENCHMARKS.md): labels come from each point's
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
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mslcore.training.labels import LabeledCloud, sharp_labels
from mslcore.training.sampling import sample_surface
from mslcore.training.scan_stray import distance_to_mesh, place_strays
from mslcore.training.scan_views import (
    SURPLUS,
    Camera,
    Render,
    initial_pitch,
    place_cameras,
    render_view,
)
from mslcore.training.shapes import ShapeError

__all__ = ["Scan", "ScanOptions", "distance_to_mesh", "scan_cloud", "simulate_scan"]

_MAX_PASSES = 6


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


def scan_cloud(
    mesh: trimesh.Trimesh, sharp_segments: np.ndarray, n_points: int, **options
) -> LabeledCloud:
    """A simulated multi-view scan of a mesh as a labeled cloud: ``simulate_scan(...).cloud``,
    with the same keyword options (``seed``, ``options``, ``name``)."""
    return simulate_scan(mesh, sharp_segments, n_points, **options).cloud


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
    cameras, centre, radius = place_cameras(vertices, (lo + hi) / 2, diagonal, options, rng)
    hole_centres, hole_radii = _holes(mesh, diagonal, options, rng)

    # render until the union of the views' kept returns holds the surface points needed
    renders: list[Render] = []
    keep: list[np.ndarray] = []
    pitch = initial_pitch(cameras, radius, n_surface)
    for attempt in range(_MAX_PASSES):
        pass_rng = np.random.default_rng([int(seed), 0x5CA9, 1, attempt])
        renders = [
            render_view(vertices, faces, face_normals, cam, pitch, pass_rng) for cam in cameras
        ]
        keep = [
            _returns(r, face_normals, cam, hole_centres, hole_radii, options, pass_rng)
            for r, cam in zip(renders, cameras)
        ]
        have = sum(int(k.sum()) for k in keep)
        if have >= n_surface:
            break
        # the count goes as pitch^-2; aim above the need so that the next pass is the last
        pitch *= float(np.sqrt(max(have, 1) / (SURPLUS * n_surface)))
        pitch *= 0.98
    else:
        raise ShapeError(f"the scan found {have} surface points, fewer than the {n_surface} needed")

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

    stray_points, stray_view = place_strays(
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
    name = f"mesh-{seed}-scan" if name is None else name
    cloud = LabeledCloud(points, clean_points, normals, labels, spacing, segments, name, stray)
    views = np.concatenate([view, stray_view])[order]
    sensors = np.array([c.sensor for c in cameras])
    return Scan(cloud, views, sensors, moved, motion)


def _holes(
    mesh: trimesh.Trimesh, diagonal: float, options: ScanOptions, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    count = int(rng.integers(options.holes[0], options.holes[1] + 1))
    centres, _ = sample_surface(mesh, count, rng) if count else (np.zeros((0, 3)), None)
    return centres, rng.uniform(*options.hole_radius, count) * diagonal


def _returns(
    render: Render,
    face_normals: np.ndarray,
    camera: Camera,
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
