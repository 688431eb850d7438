"""Files and values the tests of mslcore.io build their fixtures from.

Points on the surface of a box (or of the cube [-1, 1]^3), a made-up ``Detection`` for them, and
writers of PLY, LAS and text tables through plyfile, laspy and numpy, so every input file is
generated in code. Shared by ``test_io``, ``test_io_writers``, ``test_io_formats`` and
``hostile_files``; not a test module itself.
"""

from __future__ import annotations

import laspy
import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from mslcore.errors import InputError
from mslcore.result import Detection
from worker.warmup import warm_up_cloud

N = 200


def box_points(n: int = N, seed: int = 0) -> np.ndarray:
    """(n, 3) float64 points on the surface of a 2 x 1 x 0.5 box, in random order."""
    return warm_up_cloud(n, seed)


def unit_normals(n: int = N, seed: int = 1) -> np.ndarray:
    """(n, 3) float32 random unit vectors, seeded."""
    normals = np.random.default_rng(seed).normal(size=(n, 3))
    return (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)


def geo_points(n: int = N) -> np.ndarray:
    """Box points at georeferenced coordinates, on a 1 mm grid (exact in a 0.001-scale LAS)."""
    return np.round(box_points(n) * [40.0, 30.0, 10.0] + [5.0e5 + 50, 4.0e6 + 50, 120.0], 3)


def make_detection(points: np.ndarray, seed: int = 2, threshold: float = 0.6) -> Detection:
    """A Detection for ``points`` with seeded random sharpness, labels and normals, for writers."""
    n = len(points)
    sharpness = np.random.default_rng(seed).random(n).astype(np.float32)
    return Detection(
        points=np.asarray(points, dtype=np.float64),
        normals=unit_normals(n, seed + 1),
        sharpness=sharpness,
        labels=sharpness >= threshold,
        threshold=threshold,
        timings={"read": 0.5, "graph": 1.25},
        model={"name": "mslnet-test", "version": "0"},
    )


def rows_text(table: np.ndarray, separator: str = " ") -> str:
    """``table`` as text rows, every value exact (17 significant digits)."""
    return "\n".join(separator.join(f"{v:.17g}" for v in row) for row in table)


def write_ply_file(path, fields: dict[str, np.ndarray], *, text=False, faces=None, order="<"):
    """A PLY whose vertex element has ``fields`` (name: column), and ``faces`` as triangles."""
    n = len(next(iter(fields.values())))
    vertex = np.empty(n, dtype=[(name, values.dtype) for name, values in fields.items()])
    for name, values in fields.items():
        vertex[name] = values
    elements = [PlyElement.describe(vertex, "vertex")]
    if faces is not None:
        face = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
        face["vertex_indices"] = faces
        elements.append(PlyElement.describe(face, "face"))
    PlyData(elements, text=text, byte_order=order).write(str(path))


def xyz_fields(points: np.ndarray) -> dict[str, np.ndarray]:
    """The x, y, z columns of ``points`` as PLY fields."""
    return {axis: points[:, j] for j, axis in enumerate("xyz")}


def write_las_file(path, points: np.ndarray, *, point_format: int = 6, version: str = "1.4"):
    """A LAS at 0.001 scale around (5e5, 4e6, 0), with intensity and ground classification."""
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = [0.001, 0.001, 0.001]
    header.offsets = [5.0e5, 4.0e6, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.intensity = np.arange(len(points)) % 1000
    las.classification = np.full(len(points), 2)
    las.write(str(path))


def code_of(call) -> str:
    """The code of the InputError that ``call()`` raises (the test fails if it raises none)."""
    with pytest.raises(InputError) as caught:
        call()
    return caught.value.code


def cube_points(n: int = 120, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) points on the surface of the cube [-1, 1]^3 and their (n, 3) face normals."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1.0, 1.0, size=(n, 3))
    axis = rng.integers(0, 3, size=n)
    side = rng.choice([-1.0, 1.0], size=n)
    points[np.arange(n), axis] = side
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = side
    return points, normals


def las_file(path, points, point_format=6, compress=False):
    """A LAS (LAZ with ``compress``) of ``points`` shifted by (1000, 2000, 0); returns ``path``."""
    header = laspy.LasHeader(
        point_format=point_format, version="1.4" if point_format >= 6 else "1.2"
    )
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([1000.0, 2000.0, 0.0])
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0] + 1000.0, points[:, 1] + 2000.0, points[:, 2]
    las.intensity = np.arange(len(points), dtype=np.uint16)
    las.classification = np.full(len(points), 2, dtype=np.uint8)
    las.write(str(path), do_compress=compress)
    return path
