"""What a file declares about its cloud, from its header or a bounded sample, without reading it
all: the API inspects uploads this way and leaves the full parse to the worker. A text file's
rows and an OBJ's or ASCII STL's records have no header to count them: they are counted in
``CHUNK_BYTES`` chunks (``count_lines``, ``count_tokens``), in bounded memory.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from mslcore.errors import ErrorCode, InputError
from mslcore.io import e57, headers, las
from mslcore.io.arrays import _check_npy, _open_npz
from mslcore.io.cloud import _NORMAL_NAMES, MIN_POINTS, _check_count, _max_points, _one_line
from mslcore.io.formats import LAS_FORMATS, _head, resolve_format
from mslcore.io.text import _read_xyz

__all__ = ["INSPECT_SAMPLE_BYTES", "CloudInfo", "inspect_cloud"]


class CloudInfo(NamedTuple):
    """What a file declares about its cloud, read from its header (or a bounded sample).

    format : one of ``INPUT_FORMATS``.
    n_points : the points the header declares (PLY, LAS/LAZ, NPY/NPZ, OFF, binary STL); for text
        files the lines less the sample's header and comment lines, for OBJ the ``v`` lines, for
        STL three per facet (upper bounds: blank lines, shared vertices), for E57 the records of
        all scans (an upper bound: records flagged invalid are dropped on reading).
    has_normals : whether reading will find normals (x y z's companions nx ny nz and the like).
    float64 : whether reading will hold the coordinates as float64 (24 bytes a point, where
        float32 PLY and NPY/NPZ, and LAS/LAZ on their grid, take 12: ``mslcore.memory``).
    """

    format: str
    n_points: int
    has_normals: bool
    float64: bool = True


#: bytes of a text file parsed to inspect it (its first rows; the rest is only counted).
INSPECT_SAMPLE_BYTES = 1 << 20


def inspect_cloud(path, *, format: str | None = None) -> CloudInfo:
    """Check a file's header against its size, and say what it declares, without reading it all.

    path : a file ``read_cloud`` takes; format : as for ``read_cloud``.

    Reads a bounded number of bytes whatever the file's size (headers, record directories, an
    NPY header inside a zip member, the first ``INSPECT_SAMPLE_BYTES`` of a text file) and counts
    rows in 1 MiB chunks, so memory stays within a few MiB (an E57's XML tree, at most
    ``mslcore.io.e57_file.MAX_XML_BYTES``, about 40 MB): the API inspects uploads this way and
    leaves the full parse (NaN, degenerate clouds, a corrupt body) to the worker. Raises
    ``InputError`` for what the header alone shows: unknown format, an inconsistent or truncated
    header, fewer than ``MIN_POINTS`` or more than ``MAX_POINTS`` points.
    """
    path = Path(path)
    head = _head(path)
    format, mesh_type = resolve_format(path, format, head)
    try:
        info = _inspect(path, format, mesh_type, head)
    except InputError:
        raise
    except Exception as error:  # numpy's header parser, zipfile, a text sample that won't parse
        raise InputError(
            f"cannot read {path.name!r} as {format}: {_one_line(error)}", ErrorCode.UNREADABLE
        ) from None
    if info.n_points < MIN_POINTS:
        raise InputError(
            f"{path.name!r} holds {info.n_points} points; at least {MIN_POINTS} are needed",
            ErrorCode.TOO_FEW_POINTS,
        )
    _check_count(info.n_points, repr(path.name))
    return info


def _inspect(path: Path, format: str, mesh_type: str | None, head: bytes) -> CloudInfo:
    name, size = path.name, path.stat().st_size
    if format == "ply":
        vertex = headers.ply_header(path).element("vertex")
        if vertex is None:
            raise InputError(f"{name!r} has no vertex element", ErrorCode.UNREADABLE)
        if not all(axis in vertex.properties for axis in "xyz"):
            raise InputError(
                f"{name!r}: the vertex element has no x, y, z properties", ErrorCode.BAD_SHAPE
            )
        normals = all(axis in vertex.properties for axis in _NORMAL_NAMES)
        types = dict(zip(vertex.properties, vertex.types, strict=True))
        wide = any(types[axis] not in ("float", "float32") for axis in "xyz")
        return CloudInfo("ply", vertex.count, normals, wide)
    if format in LAS_FORMATS:
        header = headers.las_header(path)
        normals = any(
            all(axis in header.extra_dims for axis in names)
            for names in (_NORMAL_NAMES, ("NormalX", "NormalY", "NormalZ"))
            + (("normal_x", "normal_y", "normal_z"),)
        )
        wide = las.planned_frame(header) is None
        return CloudInfo(format, header.point_count, normals, wide)
    if format == "e57":
        scans = e57.inspect_e57(path, _max_points())
        return CloudInfo("e57", scans.n_points, scans.has_normals)
    if format == "npy":
        with open(path, "rb") as stream:
            array = headers.npy_header(stream, size, repr(name), _max_points())
        _check_npy(array, repr(name))
        return CloudInfo("npy", array.shape[0], array.shape[1] == 6, array.dtype != np.float32)
    if format == "npz":
        with _open_npz(path) as (_, found):
            points = found["points"]
            if points.shape[1] != 3:
                raise InputError(
                    f"'points' must be an (n, 3) array, got shape {points.shape}",
                    ErrorCode.BAD_SHAPE,
                )
            normals = "normals" in found
            if normals:
                shape = found["normals"].shape
                if shape != points.shape:
                    raise InputError(
                        f"normals must be an {points.shape} array, got shape {shape}",
                        ErrorCode.BAD_SHAPE,
                    )
        return CloudInfo("npz", points.shape[0], normals, points.dtype != np.float32)
    if format == "xyz":
        with open(path, "rb") as stream:
            sample = stream.read(INSPECT_SAMPLE_BYTES)
        if len(sample) == INSPECT_SAMPLE_BYTES and b"\n" in sample:
            sample = sample[: sample.rindex(b"\n") + 1]
        cloud = _read_xyz(path, sample)
        other_lines = sample.count(b"\n") + (not sample.endswith(b"\n")) - cloud.n_points
        return CloudInfo("xyz", count_lines(path) - other_lines, cloud.normals is not None)
    if mesh_type == "off":
        return CloudInfo("mesh", headers.off_counts(head, name, size), False)
    if mesh_type == "stl":
        triangles = headers.stl_triangles(head, name, size)
        if triangles is None:
            triangles = count_tokens(path, (b"facet",))
        return CloudInfo("mesh", 3 * triangles, False)
    if mesh_type == "obj":
        return CloudInfo("mesh", count_tokens(path, (b"\nv ", b"\nv\t"), b"\n"), False)
    raise InputError(
        f"cannot tell the mesh type of {name!r}; name it .obj, .off or .stl",
        ErrorCode.UNKNOWN_FORMAT,
    )


#: bytes read in one go when counting rows of a text or mesh file (memory stays at this).
CHUNK_BYTES = 1 << 20


def count_lines(path: Path) -> int:
    """Lines of a text file (blank ones too: an upper bound on its rows), in 1 MiB chunks."""
    count, last = 0, b"\n"
    with open(path, "rb") as stream:
        while chunk := stream.read(CHUNK_BYTES):
            count += chunk.count(b"\n")
            last = chunk[-1:]
    return count + (last != b"\n")


def count_tokens(path: Path, needles: tuple[bytes, ...], start: bytes = b"") -> int:
    """Occurrences of ``needles`` (of one length) in a file, ``start`` put before its first byte.

    Read in ``CHUNK_BYTES`` chunks; a needle across two chunks counts once.
    """
    count, carry = 0, start
    overlap = max(len(needle) for needle in needles) - 1
    with open(path, "rb") as stream:
        while chunk := stream.read(CHUNK_BYTES):
            data = carry + chunk
            count += sum(data.count(needle) for needle in needles)
            carry = data[-overlap:] if overlap else b""
    return count
