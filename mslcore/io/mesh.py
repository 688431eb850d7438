"""Meshes in (OBJ, OFF, STL, and PLY files with faces): their vertices, or points sampled on
their faces.

Read through trimesh. "vertices" keeps the vertices in file order (OBJ without trimesh's
reordering; STL's vertices merged); "surface" samples points uniformly by area, seeded, with the
normals of the faces they fall on.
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


def _read_mesh(
    path: Path, mesh_type: str, mesh_sampling: str, mesh_points: int, seed: int
) -> PointCloud:
    import trimesh

    options = {"maintain_order": True} if mesh_type == "obj" else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loaded = trimesh.load(str(path), file_type=mesh_type, process=mesh_type == "stl", **options)
    if isinstance(loaded, trimesh.Scene):
        parts = list(loaded.geometry.values())
        if not parts:
            raise InputError(f"{path.name!r} holds no geometry", ErrorCode.EMPTY)
        loaded = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    faces = getattr(loaded, "faces", None)
    has_faces = faces is not None and len(faces) > 0
    if mesh_sampling == "vertices":
        vertices = np.asarray(loaded.vertices, dtype=np.float64)
        return PointCloud(
            vertices.reshape(-1, 3), None, {}, "mesh" if mesh_type != "ply" else "ply"
        )
    if not has_faces:
        raise InputError(
            f"{path.name!r} has no faces to sample; use mesh_sampling='vertices'",
            ErrorCode.NO_FACES,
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
