"""Meshes in (OBJ, OFF, STL, and PLY files with faces): their vertices, or points sampled on
their faces.

Read through trimesh. "vertices" keeps the vertices in file order (OBJ without trimesh's
reordering, with its vertex colours; STL's vertices merged); "surface" samples points uniformly
by area, seeded, with the normals of the faces they fall on.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from mslcore.errors import ErrorCode, InputError
from mslcore.io.cloud import PointCloud

__all__ = ["MESH_SAMPLINGS"]

#: ``read_cloud(mesh_sampling=)``: a mesh's vertices, or points sampled on its faces.
MESH_SAMPLINGS = ("vertices", "surface")
#: the properties an OBJ's vertex colours are kept as: PLY's names, as E57's and LAS's colours
COLOUR_NAMES = ("red", "green", "blue")


def _obj_colours(path: Path, vertices: np.ndarray) -> dict[str, np.ndarray]:
    """The vertex colours of an OBJ whose every ``v`` line is ``v x y z r g b`` (MeshLab's and
    CloudCompare's extension), as uint8 ``red`` ``green`` ``blue`` in vertex order; none where
    a line has no colour, the values are no colours (negative, past 255, not numbers), or the
    lines' coordinates are not ``vertices`` row for row (the order trimesh gave them in).

    Values all within 0-1 are MeshLab's floats, scaled to 0-255; larger ones are 0-255 already
    (trimesh clipped those to 255: every such vertex white).
    """
    with open(path, "rb") as handle:
        lines = (line for line in handle if line[:2] in (b"v ", b"v\t"))
        try:
            table = np.loadtxt(lines, usecols=range(1, 7), ndmin=2, comments="#", encoding=None)
        except (ValueError, IndexError):  # a line without colours (or with a 4th coordinate)
            return {}
    if table.shape != (len(vertices), 6) or not np.array_equal(table[:, :3], vertices):
        return {}
    values = table[:, 3:]
    if not np.isfinite(values).all() or values.min() < 0 or values.max() > 255:
        return {}
    if values.max() <= 1:
        values = values * 255
    rgb = np.rint(values).astype(np.uint8)
    return {name: np.ascontiguousarray(rgb[:, i]) for i, name in enumerate(COLOUR_NAMES)}


def _read_mesh(
    path: Path, mesh_type: str, mesh_sampling: str, mesh_points: int, seed: int
) -> PointCloud:
    import trimesh

    options = {"maintain_order": True} if mesh_type == "obj" else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loaded = trimesh.load(str(path), file_type=mesh_type, process=False, **options)
    if isinstance(loaded, trimesh.Scene):
        parts = list(loaded.geometry.values())
        if not parts:
            raise InputError(f"{path.name!r} holds no geometry", ErrorCode.EMPTY)
        loaded = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    finite = np.isfinite(np.asarray(loaded.vertices, dtype=np.float64)).all()
    if mesh_type == "stl" and finite:
        # STL's vertices merged (each triangle repeats its own); trimesh's processing also drops
        # every triangle with a NaN or infinite vertex, so it runs on finite ones alone, and
        # the others are refused (``validate_points``, below) instead of lost without a word
        loaded.process()
    faces = getattr(loaded, "faces", None)
    has_faces = faces is not None and len(faces) > 0
    if mesh_sampling == "vertices":
        vertices = np.asarray(loaded.vertices, dtype=np.float64).reshape(-1, 3)
        colours = _obj_colours(path, vertices) if mesh_type == "obj" else {}
        return PointCloud(vertices, None, colours, "mesh" if mesh_type != "ply" else "ply")
    if not has_faces:
        raise InputError(
            f"{path.name!r} has no faces to sample; use mesh_sampling='vertices'",
            ErrorCode.NO_FACES,
        )
    if not finite:
        raise InputError(
            f"{path.name!r}: a vertex has a NaN or infinite coordinate; nothing to sample there",
            ErrorCode.NON_FINITE,
        )
    if np.min(faces) < 0:  # numpy would take -1 as the last vertex: a triangle never drawn
        raise InputError(
            f"{path.name!r}: a face refers to vertex {int(np.min(faces))}; indices start at 0",
            ErrorCode.UNREADABLE,
        )
    if not loaded.area > 0:
        raise InputError(
            f"{path.name!r}: the mesh has zero area; nothing to sample", ErrorCode.DEGENERATE
        )
    points, face_index = trimesh.sample.sample_surface(loaded, mesh_points, seed=seed)
    normals = np.asarray(loaded.face_normals[face_index], dtype=np.float32)
    return PointCloud(
        np.asarray(points, dtype=np.float64), normals, {}, "mesh" if mesh_type != "ply" else "ply"
    )
