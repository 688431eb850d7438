"""``read_cloud``: a file's format told, its reader run, and the cloud it answers validated.

Every reader's failure leaves here as one ``InputError``: the format modules raise their own with
a code, and any other exception (plyfile, trimesh, laspy, pye57, zipfile or numpy failing on a
corrupt file) becomes "unreadable", a ``MemoryError`` "too_large".
"""

from __future__ import annotations

from pathlib import Path

from mslcore.errors import ErrorCode, InputError
from mslcore.io import e57
from mslcore.io.arrays import _read_npy, _read_npz
from mslcore.io.cloud import (
    MIN_POINTS,
    PointCloud,
    _max_points,
    _one_line,
    _validate_normals,
    validate_points,
)
from mslcore.io.formats import _head, resolve_format
from mslcore.io.las import _read_las
from mslcore.io.mesh import MESH_SAMPLINGS, _read_mesh
from mslcore.io.ply import _read_ply
from mslcore.io.text import _read_xyz

__all__ = ["read_cloud"]


def read_cloud(
    path,
    *,
    format: str | None = None,
    mesh_sampling: str = "vertices",
    mesh_points: int = 100_000,
    seed: int = 0,
) -> PointCloud:
    """Read a point cloud (or a mesh as one) and validate it.

    path : str or os.PathLike of a PLY, XYZ/TXT/CSV/PTS, NPY, NPZ, OBJ/OFF/STL, LAS, LAZ or E57
        file.
    format : one of ``INPUT_FORMATS`` (or "txt", "csv", "pts", "obj", "off", "stl"); None
        detects it (``detect_format``).
    mesh_sampling : for meshes (and PLY files with faces), "vertices" takes the vertices in file
        order without normals (an OBJ's vertex colours, ``v x y z r g b``, as uint8 properties
        ``red`` ``green`` ``blue``: ``mslcore.io.mesh``); "surface" samples ``mesh_points``
        points uniformly on the faces, seeded by ``seed``, with the sampled faces' normals. A
        PLY file without faces is read as a cloud either way.

    Text files hold 3 (x y z) or 6 (x y z nx ny nz) numbers a row, separated by blanks, commas or
    semicolons, after at most a few header lines; other column counts keep columns 3.. as
    properties (named from the header when it names every column). NPY holds an (n, 3) or (n, 6)
    array, NPZ arrays ``points`` and optionally ``normals``. E57 files give every scan with its
    pose applied, merged in file order, invalid records dropped, with properties ``intensity``,
    ``red`` ``green`` ``blue`` and ``scan`` (``mslcore.io.e57.read_e57``).

    Returns a ``PointCloud``; raises ``InputError`` for every problem (see the module docstring).
    """
    if mesh_sampling not in MESH_SAMPLINGS:
        raise InputError(
            f"mesh_sampling must be one of {MESH_SAMPLINGS}, got {mesh_sampling!r}",
            ErrorCode.BAD_OPTION,
        )
    limit = _max_points()
    if mesh_sampling == "surface" and not MIN_POINTS <= int(mesh_points) <= limit:
        raise InputError(
            f"mesh_points must lie in [{MIN_POINTS}, {limit}], got {mesh_points}",
            ErrorCode.BAD_OPTION,
        )
    path = Path(path)
    format, mesh_type = resolve_format(path, format, _head(path))
    if format == "mesh" and mesh_type is None:
        raise InputError(
            f"cannot tell the mesh type of {path.name!r}; name it .obj, .off or .stl",
            ErrorCode.UNKNOWN_FORMAT,
        )
    try:
        if format == "ply":
            cloud = _read_ply(path, mesh_sampling, int(mesh_points), seed)
        elif format == "xyz":
            cloud = _read_xyz(path)
        elif format == "npy":
            cloud = _read_npy(path)
        elif format == "npz":
            cloud = _read_npz(path)
        elif format == "mesh":
            cloud = _read_mesh(path, mesh_type, mesh_sampling, int(mesh_points), seed)
        elif format == "e57":
            scans = e57.read_e57(path, _max_points())
            cloud = PointCloud(scans.points, scans.normals, scans.properties, "e57")
        else:
            cloud = _read_las(path, format)
    except InputError:
        raise
    except MemoryError:
        raise InputError(
            f"{path.name!r} is too large to read into memory", ErrorCode.TOO_LARGE
        ) from None
    except Exception as error:  # plyfile, trimesh, laspy, pye57, zipfile and numpy parse errors
        raise InputError(
            f"cannot read {path.name!r} as {format}: {_one_line(error)}", ErrorCode.UNREADABLE
        ) from None
    points = validate_points(cloud.points)
    normals = _validate_normals(cloud.normals, len(points))
    return cloud._replace(points=points, normals=normals)
