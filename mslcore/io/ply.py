"""Point clouds in, labeled files out: PLY, XYZ-like text, NPY/NPZ, OBJ/OFF/STL meshes, LAS/LAZ,
E57 scans (read only, ``mslcore.io.e57``).

Reading validates at the door: every count, offset and size a header declares is checked against
the file's size before anything is allocated (``mslcore.io.headers``), and every problem with a file
or its points raises one ``InputError`` with a one-line message and a machine-readable ``code``
("not_found", "empty", "unknown_format", "unreadable", "truncated", "bad_shape", "too_large",
"no_faces", "non_finite", "too_few_points", "degenerate"); no other exception type leaves
``read_cloud``. Writing keeps every input point in input order, adds ``sharp`` (0/1),
``sharpness`` (probability) and ``outlier`` (0/1) beside the input's own properties, and is atomic (a temporary file
in the target directory, then ``os.replace``).

This module imports no torch: the API process uses it to validate uploads.
"""

from __future__ import annotations

import copy
import json
import os
import re
import sys
import tempfile
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, NamedTuple

import numpy as np

import mslcore
from mslcore.config import OUTPUT_FORMATS
from mslcore.errors import InputError, as_points
from mslcore.io import e57, headers
from mslcore.result import Detection

#: the smallest cloud the pipeline accepts.
MIN_POINTS = 16
#: the largest cloud a file may declare; beyond it a file is refused before it is read. Readers
#: look it up on the package when they run (``max_points``), so a value set as
#: ``mslcore.io.MAX_POINTS`` (the tests lower it) reaches every format.
MAX_POINTS = 100_000_000

INPUT_FORMATS = ("ply", "xyz", "npy", "npz", "mesh", "las", "laz", "e57")
MESH_SAMPLINGS = ("vertices", "surface")
VIEWERS = ("cloudcompare", "meshlab")

#: LAS classification given to sharp points in point formats 6-10: the first "user definable"
#: class of LAS 1.4 R15 (64-255). Non-sharp points keep their own class.
LAS_SHARP_CLASS = 64
#: LAS classification given to outliers: ASPRS class 7, "low point (noise)", in every format.
LAS_NOISE_CLASS = 7
#: Point formats 0-5 hold 5-bit classes with no user-definable range: sharp points get 31, the
#: largest value the field holds, unless ``sharp_class`` says otherwise.
LAS_SHARP_CLASS_LEGACY = 31

#: file-name extension -> input format (and, for meshes, the trimesh file type).
EXTENSIONS = {
    ".ply": "ply",
    ".xyz": "xyz",
    ".txt": "xyz",
    ".csv": "xyz",
    ".pts": "xyz",
    ".asc": "xyz",
    ".npy": "npy",
    ".npz": "npz",
    ".obj": "mesh",
    ".off": "mesh",
    ".stl": "mesh",
    ".las": "las",
    ".laz": "laz",
    ".e57": "e57",
}
_FORMAT_ALIASES = {"txt": "xyz", "csv": "xyz", "pts": "xyz", "asc": "xyz"}
_MESH_TYPES = ("obj", "off", "stl")
_OBJ_KEYWORDS = {b"v", b"vn", b"vt", b"vp", b"f", b"l", b"o", b"g", b"s", b"mtllib", b"usemtl"}
_OUTPUT_EXTENSIONS = {".ply": "ply", ".json": "json", ".npz": "npz", ".las": "las", ".laz": "laz"}

_NORMAL_NAMES = ("nx", "ny", "nz")
# names the PLY writer sets itself; input properties of these names are replaced, not repeated.
_WRITTEN_NAMES = {
    "x",
    "y",
    "z",
    "nx",
    "ny",
    "nz",
    "sharp",
    "sharpness",
    "outlier",
    "scalar_sharpness",
    "quality",
}
_PLY_TYPES = {
    "i1": "char",
    "u1": "uchar",
    "i2": "short",
    "u2": "ushort",
    "i4": "int",
    "u4": "uint",
    "f4": "float",
    "f8": "double",
}
_WRITE_CHUNK = 1 << 20  # PLY records built and written at a time (~30 MB)
_FILLED = np.ones(256, dtype=bool)  # byte -> not whitespace
_FILLED[[ord(c) for c in " \t\r\n\v\f"]] = False


class PointCloud(NamedTuple):
    """A cloud as read from a file.

    points : (n, 3) float64 coordinates, finite, in file order.
    normals : (n, 3) float32 normals given by the file (not renormalised), or None.
    properties : the file's other per-point values, name -> (n,) array in its own dtype, in file
        order (PLY vertex properties, LAS dimensions, extra text columns).
    format : the input format, one of ``INPUT_FORMATS``.
    las : for LAS/LAZ input, the ``laspy.LasData`` read, so the writer keeps its point format,
        scale, offset and every dimension; None otherwise.
    """

    points: np.ndarray
    normals: np.ndarray | None
    properties: dict[str, np.ndarray]
    format: str
    las: object | None = None

    @property
    def n_points(self) -> int:
        return int(len(self.points))


# ----------------------------------------------------------------------------------- validation


def validate_points(points) -> np.ndarray:
    """Check a cloud's coordinates and return them as a contiguous (n, 3) float64 array.

    points : (n, 3) array_like of numbers.

    Raises ``InputError`` with code "bad_shape" (not (n, 3) numbers), "non_finite" (NaN or inf),
    "too_few_points" (fewer than ``MIN_POINTS``) or "degenerate" (all points equal or collinear).
    """
    points = as_points(points, min_points=MIN_POINTS)
    extent = np.ptp(points, axis=0)
    if not extent.any():
        raise InputError("all points coincide (zero extent); a cloud needs a surface", "degenerate")
    centred = (points - points.mean(axis=0)) / extent.max()
    variance = np.linalg.eigvalsh(centred.T @ centred / len(points))  # ascending
    if variance[1] <= 1e-12 * variance[2]:  # spread across the line below 1e-6 of its length
        raise InputError("all points lie on one line; a cloud needs a surface", "degenerate")
    return points


def _validate_normals(normals, n: int) -> np.ndarray | None:
    if normals is None:
        return None
    normals = np.asarray(normals)
    if normals.dtype.kind not in "biuf" or normals.shape != (n, 3):
        raise InputError(
            f"normals must be an ({n}, 3) array of numbers, got shape {normals.shape}", "bad_shape"
        )
    with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become inf
        normals = np.ascontiguousarray(normals, dtype=np.float32)
    if not np.isfinite(normals).all():
        raise InputError(
            "some normals are NaN or infinite; fix them or leave the normals out", "non_finite"
        )
    return normals


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    return text[:200]


def max_points() -> int:
    """``mslcore.io.MAX_POINTS`` as it stands now (the package's name is the one to set)."""
    return sys.modules[__package__].MAX_POINTS


def _check_count(count: int, what: str = "the file") -> None:
    limit = max_points()
    if count > limit:
        raise InputError(
            f"{what} declares {count} points; at most {limit} are accepted", "too_large"
        )


# -------------------------------------------------------------------------------------- formats


def detect_format(path) -> str:
    """The input format of a file: from its extension, else from its first bytes.

    path : str or os.PathLike.

    Returns one of ``INPUT_FORMATS``. Raises ``InputError`` "unknown_format" when neither the
    extension nor the content is recognised, "not_found" when content must be sniffed from a
    file that does not exist.
    """
    path = Path(path)
    by_extension = EXTENSIONS.get(path.suffix.lower())
    if by_extension is not None:
        return by_extension
    head = _head(path)
    sniffed = _sniff(head)
    if sniffed is None:
        raise InputError(
            f"cannot tell the format of {path.name!r}: use an extension among "
            f"{', '.join(sorted(EXTENSIONS))} or pass format=",
            "unknown_format",
        )
    return sniffed


def _head(path: Path, size: int = 4096) -> bytes:
    if not path.is_file():
        raise InputError(f"no such file: {path.name!r}", "not_found")
    try:
        with open(path, "rb") as stream:
            head = stream.read(size)
    except OSError as error:
        raise InputError(f"cannot open {path.name!r}: {_one_line(error)}", "unreadable") from None
    if not head:
        raise InputError(f"{path.name!r} is empty", "empty")
    return head


def _sniff(head: bytes) -> str | None:
    if head.startswith((b"ply\n", b"ply\r\n")):
        return "ply"
    if head.startswith(b"LASF"):
        # point data format id at byte 104: bits 6-7 set mean LAZ-compressed
        return "laz" if len(head) > 104 and head[104] & 0xC0 else "las"
    if head.startswith(e57.SIGNATURE):
        return "e57"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith(b"PK\x03\x04"):
        return "npz"
    if _mesh_type(head) is not None:
        return "mesh"
    try:
        text = head.decode("ascii")
    except UnicodeDecodeError:
        return None
    lines = [line for line in text.splitlines()[:-1] or text.splitlines() if line.strip()]
    if any(_numbers(line) is not None and len(_numbers(line)) >= 3 for line in lines[:6]):
        return "xyz"
    return None


def _mesh_type(head: bytes) -> str | None:
    if head.startswith((b"OFF", b"NOFF", b"COFF")):
        return "off"
    if head.startswith(b"solid ") and b"facet" in head:
        return "stl"  # binary STL has no magic: it needs its extension
    lines = [line.strip() for line in head.splitlines()[:-1]]
    lines = [line for line in lines if line and not line.startswith(b"#")]
    if lines and all(line.split()[0] in _OBJ_KEYWORDS for line in lines):
        return "obj" if any(line.startswith(b"v ") for line in lines) else None
    return None


def _is_laz(path: Path) -> bool:
    """Whether a LAS file's point records are LAZ-compressed (point format id bit 6 or 7)."""
    with open(path, "rb") as stream:
        head = stream.read(105)
    return len(head) > 104 and bool(head[104] & 0xC0)


def _numbers(line: str) -> list[float] | None:
    tokens = line.replace(",", " ").replace(";", " ").split()
    try:
        return [float(token) for token in tokens]
    except ValueError:
        return None


def output_format_for(path, default: str = "ply") -> str:
    """The output format of a path, from its extension (.ply .json .npz .las .laz).

    Returns ``default`` when the path has no extension. Raises ``InputError``
    "unsupported_output" for any other extension.
    """
    suffix = Path(path).suffix.lower()
    if not suffix:
        if default not in OUTPUT_FORMATS:
            raise InputError(
                f"unknown output format {default!r}; use one of {OUTPUT_FORMATS}",
                "unsupported_output",
            )
        return default
    if suffix not in _OUTPUT_EXTENSIONS:
        raise InputError(
            f"cannot write {suffix!r} files; use one of {', '.join(_OUTPUT_EXTENSIONS)}",
            "unsupported_output",
        )
    return _OUTPUT_EXTENSIONS[suffix]


# -------------------------------------------------------------------------------------- reading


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
        order without normals; "surface" samples ``mesh_points`` points uniformly on the faces,
        seeded by ``seed``, with the sampled faces' normals. A PLY file without faces is read as a
        cloud either way.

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
            f"mesh_sampling must be one of {MESH_SAMPLINGS}, got {mesh_sampling!r}", "bad_option"
        )
    limit = max_points()
    if not MIN_POINTS <= int(mesh_points) <= limit:
        raise InputError(
            f"mesh_points must lie in [{MIN_POINTS}, {limit}], got {mesh_points}", "bad_option"
        )
    path = Path(path)
    _head(path)
    mesh_type = None
    if format is None:
        format = detect_format(path)
    else:
        format = _FORMAT_ALIASES.get(format.lower(), format.lower())
        if format in _MESH_TYPES:
            format, mesh_type = "mesh", format
        if format not in INPUT_FORMATS:
            raise InputError(
                f"unknown input format {format!r}; use one of {INPUT_FORMATS}", "unknown_format"
            )
    if format == "mesh" and mesh_type is None:
        suffix = path.suffix.lower().lstrip(".")
        mesh_type = suffix if suffix in _MESH_TYPES else _mesh_type(_head(path))
        if mesh_type is None:
            raise InputError(
                f"cannot tell the mesh type of {path.name!r}; name it .obj, .off or .stl",
                "unknown_format",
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
            scans = e57.read_e57(path, max_points())
            cloud = PointCloud(scans.points, scans.normals, scans.properties, "e57")
        else:
            cloud = _read_las(path, format)
    except InputError:
        raise
    except MemoryError:
        raise InputError(f"{path.name!r} is too large to read into memory", "too_large") from None
    except Exception as error:  # plyfile, trimesh, laspy, pye57, zipfile and numpy parse errors
        raise InputError(
            f"cannot read {path.name!r} as {format}: {_one_line(error)}", "unreadable"
        ) from None
    points = validate_points(cloud.points)
    normals = _validate_normals(cloud.normals, len(points))
    return cloud._replace(points=points, normals=normals)


class CloudInfo(NamedTuple):
    """What a file declares about its cloud, read from its header (or a bounded sample).

    format : one of ``INPUT_FORMATS``.
    n_points : the points the header declares (PLY, LAS/LAZ, NPY/NPZ, OFF, binary STL); for text
        files the lines less the sample's header and comment lines, for OBJ the ``v`` lines, for
        STL three per facet (upper bounds: blank lines, shared vertices), for E57 the records of
        all scans (an upper bound: records flagged invalid are dropped on reading).
    has_normals : whether reading will find normals (x y z's companions nx ny nz and the like).
    """

    format: str
    n_points: int
    has_normals: bool


#: bytes of a text file parsed to inspect it (its first rows; the rest is only counted).
INSPECT_SAMPLE_BYTES = 1 << 20


def inspect_cloud(path, *, format: str | None = None) -> CloudInfo:
    """Check a file's header against its size, and say what it declares, without reading it all.

    path : a file ``read_cloud`` takes; format : as for ``read_cloud``.

    Reads a bounded number of bytes whatever the file's size (headers, record directories, an
    NPY header inside a zip member, the first ``INSPECT_SAMPLE_BYTES`` of a text file) and counts
    rows in 1 MiB chunks, so memory stays within a few MiB (an E57's XML tree, at most
    ``mslcore.io.e57.MAX_XML_BYTES``, about 40 MB): the API inspects uploads this way and
    leaves the full parse (NaN, degenerate clouds, a corrupt body) to the worker. Raises
    ``InputError`` for what the header alone shows: unknown format, an inconsistent or truncated
    header, fewer than ``MIN_POINTS`` or more than ``MAX_POINTS`` points.
    """
    path = Path(path)
    head = _head(path)
    if format is None:
        format = detect_format(path)
    else:
        format = _FORMAT_ALIASES.get(format.lower(), format.lower())
        format = "mesh" if format in _MESH_TYPES else format
        if format not in INPUT_FORMATS:
            raise InputError(
                f"unknown input format {format!r}; use one of {INPUT_FORMATS}", "unknown_format"
            )
    try:
        info = _inspect(path, format, head)
    except InputError:
        raise
    except Exception as error:  # numpy's header parser, zipfile, a text sample that won't parse
        raise InputError(
            f"cannot read {path.name!r} as {format}: {_one_line(error)}", "unreadable"
        ) from None
    if info.n_points < MIN_POINTS:
        raise InputError(
            f"{path.name!r} holds {info.n_points} points; at least {MIN_POINTS} are needed",
            "too_few_points",
        )
    _check_count(info.n_points, repr(path.name))
    return info


def _inspect(path: Path, format: str, head: bytes) -> CloudInfo:
    name, size = path.name, path.stat().st_size
    if format == "ply":
        vertex = headers.ply_header(path).element("vertex")
        if vertex is None:
            raise InputError(f"{name!r} has no vertex element", "unreadable")
        if not all(axis in vertex.properties for axis in "xyz"):
            raise InputError(f"{name!r}: the vertex element has no x, y, z properties", "bad_shape")
        normals = all(axis in vertex.properties for axis in _NORMAL_NAMES)
        return CloudInfo("ply", vertex.count, normals)
    if format in ("las", "laz"):
        las = headers.las_header(path)
        normals = any(
            all(axis in las.extra_dims for axis in names)
            for names in (_NORMAL_NAMES, ("NormalX", "NormalY", "NormalZ"))
            + (("normal_x", "normal_y", "normal_z"),)
        )
        return CloudInfo(format, las.point_count, normals)
    if format == "e57":
        scans = e57.inspect_e57(path, max_points())
        return CloudInfo("e57", scans.n_points, scans.has_normals)
    if format == "npy":
        with open(path, "rb") as stream:
            array = headers.npy_header(stream, size, repr(name), max_points())
        _check_npy(array, repr(name))
        return CloudInfo("npy", array.shape[0], array.shape[1] == 6)
    if format == "npz":
        headers.check_zip_directory(path)
        with zipfile.ZipFile(path) as archive:
            members = set(archive.namelist())
            if "points.npy" not in members:
                raise InputError(
                    f"{name!r} has no 'points' array (found {sorted(members)[:5]})", "bad_shape"
                )
            points = headers.npz_member(archive, "points.npy", "'points'", max_points())
            _check_npy(points, "'points'")
            if points.shape[1] != 3:
                raise InputError(
                    f"'points' must be an (n, 3) array, got shape {points.shape}", "bad_shape"
                )
            normals = "normals.npy" in members
            if normals:
                shape = headers.npz_member(archive, "normals.npy", "'normals'", max_points()).shape
                if shape != points.shape:
                    raise InputError(
                        f"normals must be an {points.shape} array, got shape {shape}", "bad_shape"
                    )
        return CloudInfo("npz", points.shape[0], normals)
    if format == "xyz":
        with open(path, "rb") as stream:
            sample = stream.read(INSPECT_SAMPLE_BYTES)
        if len(sample) == INSPECT_SAMPLE_BYTES and b"\n" in sample:
            sample = sample[: sample.rindex(b"\n") + 1]
        cloud = _read_xyz(path, sample)
        other_lines = sample.count(b"\n") + (not sample.endswith(b"\n")) - cloud.n_points
        return CloudInfo("xyz", headers.count_lines(path) - other_lines, cloud.normals is not None)
    suffix = path.suffix.lower().lstrip(".")
    mesh_type = suffix if suffix in _MESH_TYPES else _mesh_type(head)
    if mesh_type == "off":
        return CloudInfo("mesh", headers.off_counts(head, name, size), False)
    if mesh_type == "stl":
        triangles = headers.stl_triangles(head, name, size)
        if triangles is None:
            triangles = headers.count_tokens(path, (b"facet",))
        return CloudInfo("mesh", 3 * triangles, False)
    if mesh_type == "obj":
        return CloudInfo("mesh", headers.count_tokens(path, (b"\nv ", b"\nv\t"), b"\n"), False)
    raise InputError(
        f"cannot tell the mesh type of {name!r}; name it .obj, .off or .stl", "unknown_format"
    )


def _split_normals(table: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray | None, dict]:
    points = np.empty((len(table["x"]), 3), dtype=np.float64)
    for axis, name in enumerate("xyz"):
        points[:, axis] = table[name]
    normals = None
    if all(name in table for name in _NORMAL_NAMES):
        normals = np.column_stack([table[name] for name in _NORMAL_NAMES])
    skip = {"x", "y", "z", *(_NORMAL_NAMES if normals is not None else ())}
    return points, normals, {name: values for name, values in table.items() if name not in skip}


def _read_ply(path: Path, mesh_sampling: str, mesh_points: int, seed: int) -> PointCloud:
    from plyfile import PlyData

    header = headers.ply_header(path)  # element counts checked against the file's size
    counts = {element.name: element.count for element in header.elements}
    if "vertex" not in counts:
        raise InputError(f"{path.name!r} has no vertex element", "unreadable")
    _check_count(counts["vertex"], repr(path.name))
    if mesh_sampling == "surface" and counts.get("face", 0) > 0:
        return _read_mesh(path, "ply", mesh_sampling, mesh_points, seed)
    vertex = PlyData.read(str(path))["vertex"].data
    names = vertex.dtype.names or ()
    if not all(name in names for name in "xyz"):
        raise InputError(
            f"{path.name!r}: the vertex element has no x, y, z properties", "bad_shape"
        )
    # coordinates straight from the (memory-mapped) file into float64: no second full copy
    table = {
        name: vertex[name] if name in ("x", "y", "z") else np.array(vertex[name])
        for name in names
        if vertex.dtype[name].kind in "biuf"
    }
    points, normals, properties = _split_normals(table)
    return PointCloud(points, normals, properties, "ply")


def _read_xyz(path: Path, data: bytes | None = None) -> PointCloud:
    """Parse a text table: the whole file, or ``data`` (the API inspects a sample that way)."""
    data = path.read_bytes() if data is None else data
    lines = data[: 1 << 16].splitlines()
    header_lines, names = 0, None
    for line in lines[:8]:
        numbers = _numbers(line.decode("ascii", "replace"))
        if numbers is not None and len(numbers) >= 3:
            break
        header_lines += 1
        if line.strip():
            names = (
                line.decode("ascii", "replace")
                .lstrip("#/ ")
                .replace(",", " ")
                .replace(";", " ")
                .split()
            )
    else:
        raise InputError(
            f"{path.name!r}: no row of at least 3 numbers in its first lines", "unreadable"
        )
    columns = len(numbers)
    body_start = 0
    for _ in range(header_lines):
        body_start = data.index(b"\n", body_start) + 1
    body = data[body_start:].replace(b",", b" ").replace(b";", b" ")
    if b"#" in body or b"//" in body:  # comment lines (or trailing comments) after the header
        body = re.sub(rb"(#|//)[^\n]*", b"", body)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            values = np.fromstring(body, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            raise InputError(
                f"{path.name!r}: a value is not a number (only numbers may follow the header)",
                "unreadable",
            ) from None
    lengths = _row_lengths(body)
    if values.size != lengths.sum() or not (lengths == columns).all():
        bad = int(np.count_nonzero(lengths != columns))
        raise InputError(
            f"{path.name!r}: {bad} rows do not hold {columns} numbers like the first", "bad_shape"
        )
    table = values.reshape(len(lengths), columns)
    return _table_columns(table, names if names is not None and len(names) == columns else None)


def _table_columns(table: np.ndarray, names: list[str] | None) -> PointCloud:
    """Split a text table into points, normals and properties, by header names or by position.

    With a header naming x, y, z those columns are the points and nx ny nz (or normal_x ...) the
    normals, wherever they stand. Without: columns 0-2 are the points, and columns 3-5 of a
    6-column table are normals when they have unit length; other columns are properties.
    """
    columns = table.shape[1]
    index = (
        {} if names is None else {name.lower(): i for i, name in reversed(list(enumerate(names)))}
    )
    if all(axis in index for axis in "xyz"):
        xyz = [index[axis] for axis in "xyz"]
        normal_names = next(
            (
                triple
                for triple in (_NORMAL_NAMES, ("normal_x", "normal_y", "normal_z"))
                if all(name in index for name in triple)
            ),
            None,
        )
        normal = [index[name] for name in normal_names] if normal_names else []
    else:
        names, xyz = None, [0, 1, 2]
        normal = [3, 4, 5] if columns == 6 and _looks_like_normals(table[:, 3:]) else []
    used = set(xyz) | set(normal)
    extra = {
        (names[i] if names else f"field_{i}"): np.ascontiguousarray(table[:, i])
        for i in range(columns)
        if i not in used
    }
    normals = table[:, normal] if normal else None
    return PointCloud(table[:, xyz], normals, extra, "xyz")


def _row_lengths(body: bytes) -> np.ndarray:
    """Numbers (blank-separated tokens) on each non-blank line, without a Python loop over lines."""
    chars = np.frombuffer(body, dtype=np.uint8)
    if chars.size == 0:
        return np.zeros(0, dtype=np.int64)
    filled = _FILLED[chars]
    starts = np.flatnonzero(filled[1:] & ~filled[:-1]) + 1
    if filled[0]:
        starts = np.concatenate([[0], starts])
    breaks = np.searchsorted(starts, np.flatnonzero(chars == 10))
    counts = np.diff(np.concatenate([[0], breaks, [len(starts)]]))
    return counts[counts > 0]


def _looks_like_normals(columns: np.ndarray) -> bool:
    length = np.linalg.norm(columns, axis=1)
    return bool(np.mean((np.abs(length - 1.0) < 0.05) | (length == 0.0)) >= 0.9)


def _table_cloud(array: np.ndarray, fmt: str, what: str) -> PointCloud:
    if array.ndim != 2 or array.shape[1] not in (3, 6):
        raise InputError(
            f"{what} must be an (n, 3) or (n, 6) array, got shape {array.shape}", "bad_shape"
        )
    normals = array[:, 3:6] if array.shape[1] == 6 else None
    return PointCloud(array[:, :3], normals, {}, fmt)


def _check_npy(header: headers.NpyHeader, what: str) -> None:
    shape = header.shape
    if len(shape) != 2 or shape[1] not in (3, 6):
        raise InputError(
            f"{what} must be an (n, 3) or (n, 6) array of numbers, got {shape} of {header.dtype}",
            "bad_shape",
        )
    _check_count(shape[0], what)


def _read_npy(path: Path) -> PointCloud:
    what = repr(path.name)
    with open(path, "rb") as stream:
        _check_npy(headers.npy_header(stream, path.stat().st_size, what, max_points()), what)
        stream.seek(0)
        array = np.lib.format.read_array(stream, allow_pickle=False)
    return _table_cloud(array, "npy", what)


def _read_npz(path: Path) -> PointCloud:
    headers.check_zip_directory(path)  # before zipfile reads the directory into memory
    with zipfile.ZipFile(path) as archive:
        members = set(archive.namelist())
        if "points.npy" not in members:
            raise InputError(
                f"{path.name!r} has no 'points' array (found {sorted(members)[:5]})", "bad_shape"
            )
        arrays = {}
        for name in ("points", "normals"):
            if f"{name}.npy" in members:
                what = repr(name)
                _check_npy(headers.npz_member(archive, f"{name}.npy", what, max_points()), what)
                with archive.open(f"{name}.npy") as stream:
                    arrays[name] = np.lib.format.read_array(stream, allow_pickle=False)
    points, normals = arrays["points"], arrays.get("normals")
    if points.shape[1] != 3:
        raise InputError(f"'points' must be an (n, 3) array, got shape {points.shape}", "bad_shape")
    return PointCloud(points, normals, {}, "npz")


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
            raise InputError(f"{path.name!r} holds no geometry", "empty")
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
            f"{path.name!r} has no faces to sample; use mesh_sampling='vertices'", "no_faces"
        )
    if not loaded.area > 0:
        raise InputError(f"{path.name!r}: the mesh has zero area; nothing to sample", "degenerate")
    points, face_index = trimesh.sample.sample_surface(loaded, mesh_points, seed=seed)
    normals = np.asarray(loaded.face_normals[face_index], dtype=np.float32)
    return PointCloud(
        np.asarray(points, dtype=np.float64), normals, {}, "mesh" if mesh_type != "ply" else "ply"
    )


def _check_laz_chunks(path: Path, header, count: int) -> None:
    """Refuse a LAZ file whose chunk table is out of place or lists absurdly many chunks.

    lazrs allocates the table before reading it and aborts the process (no exception) when that
    fails, so a corrupted count must be caught here.
    """
    size = path.stat().st_size
    with open(path, "rb") as stream:
        stream.seek(header.offset_to_point_data)
        table = int.from_bytes(stream.read(8), "little", signed=True)
        if table == -1:  # written at the end of the file by writers that cannot seek back
            stream.seek(max(size - 8, 0))
            table = int.from_bytes(stream.read(8), "little", signed=True)
        if not header.offset_to_point_data + 8 <= table <= size - 8:
            raise InputError(
                f"{path.name!r} is truncated or corrupt: its LAZ chunk table is missing",
                "truncated",
            )
        stream.seek(table + 4)
        chunks = int.from_bytes(stream.read(4), "little")
    if chunks > min(count + 1, size):
        raise InputError(
            f"{path.name!r} is corrupt: its LAZ chunk table lists {chunks} chunks", "unreadable"
        )
    for vlr in header.vlrs:
        if (
            getattr(vlr, "user_id", "") == "laszip encoded"
            and len(getattr(vlr, "record_data", b"")) >= 16
        ):
            chunk_size = int.from_bytes(vlr.record_data[12:16], "little")
            if chunk_size != 0xFFFFFFFF and chunk_size > 1 << 24:
                raise InputError(
                    f"{path.name!r} is corrupt: LAZ chunks of {chunk_size} points", "unreadable"
                )


def _read_las(path: Path, fmt: str) -> PointCloud:
    import laspy

    headers.las_header(path)  # VLR count, offsets and point count checked against the size
    compressed = _is_laz(path)
    backend = laspy.LazBackend.Lazrs if compressed else None
    with laspy.open(str(path), laz_backend=backend) as reader:
        header = reader.header
        count = int(header.point_count)
        _check_count(count, repr(path.name))
        if compressed:
            _check_laz_chunks(path, header, count)
        if not compressed:
            needed = header.offset_to_point_data + count * header.point_format.size
            if needed > path.stat().st_size:
                raise InputError(
                    f"{path.name!r} is truncated: its header promises {count} points", "truncated"
                )
        las = reader.read()
    if len(las.points) != count:
        raise InputError(
            f"{path.name!r} is truncated: {len(las.points)} of {count} points read", "truncated"
        )
    points = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(
        np.float64
    )
    properties = {}
    for name in las.point_format.dimension_names:
        if name in ("X", "Y", "Z"):
            continue
        values = np.asarray(las[name])
        if values.ndim == 1:
            properties[name] = values.astype(np.uint8) if values.dtype == bool else values
    normals = None
    for names in (
        _NORMAL_NAMES,
        ("NormalX", "NormalY", "NormalZ"),
        ("normal_x", "normal_y", "normal_z"),
    ):
        if all(name in properties for name in names):
            normals = np.column_stack([properties.pop(name) for name in names]).astype(np.float32)
            break
    return PointCloud(points, normals, properties, fmt, las)


# -------------------------------------------------------------------------------------- writing


def write_detection(
    path,
    cloud: PointCloud,
    detection: Detection,
    *,
    format: str | None = None,
    ascii: bool = False,
    include_sharpness: bool = True,
    viewer: str | None = None,
    sharp_class: int | None = None,
) -> None:
    """Write a detection for every point of ``cloud``, atomically.

    path : str or os.PathLike; its extension gives the format unless ``format`` is given
        (``output_format_for``).
    cloud : the ``PointCloud`` read (its properties, and for LAS its records, are kept).
    detection : the ``Detection`` for ``cloud``, one entry per point in input order.
    format : "ply", "json", "npz", "las" or "laz".
    ascii : PLY only: ascii instead of binary little-endian.
    include_sharpness : JSON only: add the per-point ``sharpness`` list (4 decimals).
    viewer : PLY only: "cloudcompare" adds ``scalar_sharpness`` (a scalar field there), "meshlab"
        adds ``quality`` (the one per-vertex scalar MeshLab reads); None adds neither.
    sharp_class : LAS/LAZ only: the classification of sharp points; None takes
        ``LAS_SHARP_CLASS`` (64, user definable in LAS 1.4) for point formats 6-10 and
        ``LAS_SHARP_CLASS_LEGACY`` (31) for formats 0-5. Non-sharp points keep their class.

    PLY: x y z (float32 when lossless, else float64), the input's other properties in input order,
    then ``nx ny nz`` float32 (the detection's normals), ``sharp`` uchar 0/1, ``sharpness``
    float32 and ``outlier`` uchar 0/1. JSON: n_points, n_sharp, n_outliers, threshold, band,
    min_feature_points, network_points (every point at full resolution, fewer for a preview),
    tiles, sharp_indices, outlier_indices, sharpness, timings, model, mslnet_version. NPZ:
    points, normals, sharp (uint8), sharpness (float32), outlier (uint8). LAS/LAZ (LAS input
    only): the input's records, point format, scale and offset, extra-bytes dimensions
    ``sharpness`` (float32) and ``outlier`` (uint8), sharp points classified ``sharp_class``
    and outliers ``LAS_NOISE_CLASS`` (7, noise).

    Raises ``InputError`` "unsupported_output" for an unknown format, or LAS output without LAS
    input; ``ValueError`` when ``detection`` does not match ``cloud``.
    """
    fmt = output_format_for(path) if format is None else format.lower()
    if fmt not in OUTPUT_FORMATS:
        raise InputError(f"cannot write {fmt!r}; use one of {OUTPUT_FORMATS}", "unsupported_output")
    if viewer is not None and viewer not in VIEWERS:
        raise InputError(f"viewer must be one of {VIEWERS} or None, got {viewer!r}", "bad_option")
    if fmt in ("las", "laz") and cloud.las is None:
        raise InputError(
            f"{fmt.upper()} output needs LAS/LAZ input (this one was {cloud.format}); write ply, json or npz",
            "unsupported_output",
        )
    if detection.n_points != cloud.n_points:
        raise ValueError(
            f"the detection has {detection.n_points} points but the cloud {cloud.n_points}"
        )
    if fmt == "ply":
        _write_atomically(path, lambda stream: _write_ply(stream, cloud, detection, ascii, viewer))
    elif fmt == "json":
        summary = detection_summary(detection, include_sharpness=include_sharpness)
        text = json.dumps(summary, allow_nan=False, separators=(",", ":")).encode()
        _write_atomically(path, lambda stream: stream.write(text))
    elif fmt == "npz":
        _write_atomically(path, lambda stream: _write_npz(stream, detection))
    else:
        las = _labeled_las(cloud.las, detection, sharp_class)
        _write_atomically(path, lambda stream: las.write(stream, do_compress=fmt == "laz"))


def detection_summary(detection: Detection, *, include_sharpness: bool = True) -> dict:
    """The JSON document of a detection, as a dict of plain Python values."""
    summary = {
        "n_points": detection.n_points,
        "n_sharp": detection.n_sharp,
        "n_outliers": detection.n_outliers,
        "threshold": float(detection.threshold),
        "band": detection.band,
        "min_feature_points": detection.min_feature_points,
        "network_points": detection.network_points,
        "tiles": detection.tiles,
        "sharp_indices": np.flatnonzero(detection.labels).tolist(),
        "outlier_indices": []
        if detection.outliers is None
        else np.flatnonzero(detection.outliers).tolist(),
    }
    if include_sharpness:
        summary["sharpness"] = np.round(
            np.asarray(detection.sharpness, dtype=np.float64), 4
        ).tolist()
    summary["timings"] = {
        str(stage): float(seconds) for stage, seconds in detection.timings.items()
    }
    summary["model"] = {str(key): str(value) for key, value in detection.model.items()}
    summary["mslnet_version"] = mslcore.__version__
    return summary


def _write_atomically(path, write: Callable[[IO[bytes]], object]) -> None:
    path = Path(path)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, 0o644)
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise


def ply_vertex_array(
    cloud: PointCloud,
    detection: Detection,
    viewer: str | None = None,
    rows: slice = slice(None),
    xyz_dtype: np.dtype | None = None,
) -> np.ndarray:
    """The PLY vertex records of a detection: (n,) structured little-endian array, in file order.

    rows : the records of a contiguous slice of the points only (the writer goes chunk by
        chunk, so a large cloud's records never exist whole).
    xyz_dtype : the coordinates' type; default float32 when that is lossless for these rows,
        else float64 (``_ply_xyz_dtype`` decides it once for a whole cloud).
    """
    points = np.asarray(detection.points if cloud is None else cloud.points)[rows]
    if xyz_dtype is None:
        xyz_dtype = _ply_xyz_dtype(points)
    columns: list[tuple[str, np.ndarray]] = [
        (axis, points[:, i].astype(xyz_dtype)) for i, axis in enumerate("xyz")
    ]
    for name, values in cloud.properties.items():
        if name not in _WRITTEN_NAMES and np.ndim(values) == 1:
            columns.append((name, _ply_values(np.asarray(values)[rows])))
    normals = np.asarray(detection.normals[rows], dtype=np.float32)
    columns += [(axis, normals[:, i]) for i, axis in enumerate(_NORMAL_NAMES)]
    sharpness = np.asarray(detection.sharpness[rows], dtype=np.float32)
    columns.append(("sharp", np.asarray(detection.labels[rows]).astype(np.uint8)))
    columns.append(("sharpness", sharpness))
    columns.append(("outlier", detection.outlier_flags(rows)))
    if viewer == "cloudcompare":
        columns.append(("scalar_sharpness", sharpness))
    elif viewer == "meshlab":
        columns.append(("quality", sharpness))
    dtype = np.dtype([(name, values.dtype.newbyteorder("<")) for name, values in columns])
    records = np.empty(len(points), dtype=dtype)
    for name, values in columns:
        records[name] = values
    return records


def _ply_xyz_dtype(points: np.ndarray, chunk: int = 1 << 20) -> np.dtype:
    """float32 when every coordinate survives the cast to it, else float64 (chunk by chunk)."""
    for start in range(0, len(points), chunk):
        part = np.asarray(points[start : start + chunk], dtype=np.float64)
        if not np.array_equal(part.astype(np.float32), part):
            return np.dtype(np.float64)
    return np.dtype(np.float32)


def _ply_values(values: np.ndarray) -> np.ndarray:
    """Cast a property to a type PLY has (bool -> uint8, 64-bit ints -> int32 or float64)."""
    if values.dtype == bool:
        return values.astype(np.uint8)
    if values.dtype.kind in "iu" and values.dtype.itemsize == 8:
        if values.size == 0 or (values.min() >= -(2**31) and values.max() < 2**31):
            return values.astype(np.int32)
        return values.astype(np.float64)
    if values.dtype.kind == "f" and values.dtype.itemsize == 2:
        return values.astype(np.float32)
    return values


def _write_ply(
    stream: IO[bytes], cloud: PointCloud, detection: Detection, ascii: bool, viewer
) -> None:
    xyz_dtype = _ply_xyz_dtype(cloud.points)
    records = ply_vertex_array(cloud, detection, viewer, slice(0, 1), xyz_dtype)  # the layout
    model = " ".join(f"{key}={value}" for key, value in detection.model.items())
    lines = [
        "ply",
        "format ascii 1.0" if ascii else "format binary_little_endian 1.0",
        f"comment mslnet {mslcore.__version__} {model} threshold={detection.threshold:g} band={detection.band} min_feature_points={detection.min_feature_points} network_points={detection.network_points} tiles={detection.tiles}".replace(
            "\n", " "
        ),
        f"element vertex {cloud.n_points}",
    ]
    lines += [
        f"property {_PLY_TYPES[records.dtype[name].str[1:]]} {name}" for name in records.dtype.names
    ]
    lines.append("end_header")
    stream.write(("\n".join(lines) + "\n").encode("ascii", "replace"))
    formats = []
    for name in records.dtype.names:
        kind = records.dtype[name]
        formats.append("%d" if kind.kind in "iu" else "%.9g" if kind.itemsize == 4 else "%.17g")
    for start in range(0, cloud.n_points, _WRITE_CHUNK):
        rows = slice(start, min(cloud.n_points, start + _WRITE_CHUNK))
        records = ply_vertex_array(cloud, detection, viewer, rows, xyz_dtype)
        if ascii:
            np.savetxt(stream, records, fmt=formats, delimiter=" ")
        else:
            stream.write(memoryview(records.view(np.uint8)))


def _write_npz(stream: IO[bytes], detection: Detection) -> None:
    np.savez(
        stream,
        points=np.asarray(detection.points, dtype=np.float64),
        normals=np.asarray(detection.normals, dtype=np.float32),
        sharp=np.asarray(detection.labels).astype(np.uint8),
        sharpness=np.asarray(detection.sharpness, dtype=np.float32),
        outlier=detection.outlier_flags(),
    )


def _labeled_las(source, detection: Detection, sharp_class: int | None):
    """A copy of the input LasData with ``sharpness`` and ``outlier`` (extra bytes), sharp
    points classified ``sharp_class`` and outliers ``LAS_NOISE_CLASS``."""
    import laspy

    legacy = source.header.point_format.id < 6
    largest = 31 if legacy else 255
    if sharp_class is None:
        sharp_class = LAS_SHARP_CLASS_LEGACY if legacy else LAS_SHARP_CLASS
    if not 0 <= int(sharp_class) <= largest:
        raise InputError(
            f"sharp_class must lie in [0, {largest}] for LAS point format {source.header.point_format.id}",
            "bad_option",
        )
    las = laspy.LasData(header=copy.deepcopy(source.header), points=source.points.copy())
    if "sharpness" not in las.point_format.dimension_names:
        las.add_extra_dim(
            laspy.ExtraBytesParams(
                name="sharpness", type=np.float32, description="MSL-Net sharpness"
            )
        )
    if "outlier" not in las.point_format.dimension_names:
        las.add_extra_dim(
            laspy.ExtraBytesParams(name="outlier", type=np.uint8, description="MSL-Net stray point")
        )
    las["sharpness"] = np.asarray(detection.sharpness, dtype=np.float32)
    las["outlier"] = detection.outlier_flags()
    labels = np.asarray(detection.labels, dtype=bool)
    classification = np.asarray(las.classification).copy()
    classification[labels] = sharp_class
    if detection.outliers is not None:
        classification[detection.outliers] = LAS_NOISE_CLASS
    las.classification = classification
    return las
