"""The sensors of a simulated scan and what each one sees: placed around the part, each view
shoots a grid of jittered rays and keeps each ray's first hit, found exactly by rasterising the
triangles into the view's depth buffer (perspective projection keeps triangles triangles, and
each covered pixel's depth is its ray's intersection with the face's plane).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

if TYPE_CHECKING:
    from mslcore.training.scan import ScanOptions

SURPLUS = 1.15  # render this many times the points needed, then subsample the union


class Camera(NamedTuple):
    sensor: np.ndarray  # (3,)
    forward: np.ndarray  # (3,) unit, towards the part
    right: np.ndarray
    up: np.ndarray
    tan_half: float  # the image spans [-tan_half, tan_half]^2 in tangent coordinates


class Render(NamedTuple):
    """The hits of one view: clean positions, faces, unit ray directions, ray lengths."""

    points: np.ndarray
    faces: np.ndarray
    directions: np.ndarray
    lengths: np.ndarray
    depth: np.ndarray  # (w, w) first-hit depth along the forward axis (inf: no hit)
    rays: np.ndarray  # (w, w, 3) unnormalised ray directions (forward component 1)


def place_cameras(
    vertices: np.ndarray,
    centre: np.ndarray,
    diagonal: float,
    options: ScanOptions,
    rng: np.random.Generator,
) -> tuple[list[Camera], np.ndarray, float]:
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
        cameras.append(Camera(sensor, forward, right, up, float(np.tan(min(half * 1.02, 1.5)))))
    return cameras, centre, radius


def initial_pitch(cameras: list[Camera], radius: float, n: int) -> float:
    """A first angular pitch: the parts' discs as seen from the sensors, half covered, hold n
    returns in all."""
    disc = sum(np.pi * (radius / np.linalg.norm(c.sensor)) ** 2 for c in cameras)
    return float(np.sqrt(0.3 * disc / (SURPLUS * n)))


def render_view(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_normals: np.ndarray,
    camera: Camera,
    pitch: float,
    rng: np.random.Generator,
) -> Render:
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
    return Render(points, face[hit], ray / norms[:, None], depth[hit] * norms, depth, rays)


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
