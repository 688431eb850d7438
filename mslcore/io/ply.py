"""PLY in and out: vertex elements read through plyfile, labeled vertices written here.

Reading checks the header's element counts against the file's size (``mslcore.io.headers``),
then lets plyfile parse the file; a PLY with faces is sampled as a mesh when asked
(``mslcore.io.mesh``). Writing does not go through plyfile: ``PlyElement.describe`` needs a
cloud's whole structured array, and a 20M-point cloud's records would be about 600 MB more at
once, so the writer builds and writes the records ``_WRITE_CHUNK`` points at a time.
"""

from __future__ import annotations

import io
import re
import warnings
from pathlib import Path
from typing import IO

import numpy as np

import mslcore
from mslcore.errors import ErrorCode, InputError, InputWarning
from mslcore.io import headers
from mslcore.io.cloud import _NORMAL_NAMES, PointCloud, _check_count
from mslcore.io.mesh import _read_mesh
from mslcore.result import Detection

__all__ = ["VIEWERS", "ply_vertex_array"]

#: ``write_detection(viewer=)``: the scalar field each viewer shows, a copy of ``sharpness``
_VIEWER_FIELDS = {"cloudcompare": "scalar_sharpness", "meshlab": "quality"}
VIEWERS = tuple(_VIEWER_FIELDS)

# names the PLY writer always sets itself; input properties of these names are replaced, not
# repeated. A viewer's field is replaced only when that viewer's copy is written: MeshLab writes
# its own per-vertex ``quality`` (a curvature, a distance) and CloudCompare its ``scalar_*``
# fields, which the input keeps otherwise.
_WRITTEN_NAMES = {"x", "y", "z", *_NORMAL_NAMES, "sharp", "sharpness", "outlier"}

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


class _AsciiHeader(io.BufferedReader):
    """A PLY file as plyfile reads it, each non-ASCII byte of its header (its first
    ``header_bytes``) read as ``?``; the body is the file's own (plyfile maps it from here).

    plyfile decodes the header as ASCII and refused a UTF-8 comment (MeshLab's ``comment
    TextureFile Фото.jpg``) as unreadable, where the API's inspection had taken the upload.
    plyfile reads a header a byte at a time, so ``_read_ply`` opens only such a file this way
    (a 1 MB header of comments: 0.7 s through plyfile alone, 4.8 s through this reader).
    """

    _ASCII = bytes(range(128)) + b"?" * 128

    def __init__(self, path: Path, header_bytes: int) -> None:
        super().__init__(io.FileIO(path, "rb"))
        self._header_bytes = header_bytes

    def read(self, size: int | None = -1) -> bytes:
        start = self.tell()
        data = super().read(size)
        if start < self._header_bytes:
            cut = self._header_bytes - start
            data = data[:cut].translate(self._ASCII) + data[cut:]
        return data


def _split_normals(table: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray | None, dict]:
    single = all(table[name].dtype.str[1:] == "f4" for name in "xyz")  # float32 stays float32
    points = np.empty((len(table["x"]), 3), dtype=np.float32 if single else np.float64)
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
        raise InputError(f"{path.name!r} has no vertex element", ErrorCode.UNREADABLE)
    _check_count(counts["vertex"], repr(path.name))
    if mesh_sampling == "surface" and counts.get("face", 0) > 0:
        return _read_mesh(path, "ply", mesh_sampling, mesh_points, seed)
    if header.ascii:
        data = PlyData.read(str(path))
    else:
        with _AsciiHeader(path, header.header_bytes) as stream:
            data = PlyData.read(stream)
    vertex = data["vertex"].data
    notes = _notes(data.comments, data.obj_info)
    names = vertex.dtype.names or ()
    if not all(name in names for name in "xyz"):
        raise InputError(
            f"{path.name!r}: the vertex element has no x, y, z properties", ErrorCode.BAD_SHAPE
        )
    # coordinates straight from the (memory-mapped) file into one array: no second full copy
    table = {
        name: vertex[name] if name in ("x", "y", "z") else np.array(vertex[name])
        for name in names
        if vertex.dtype[name].kind in "biuf"
    }
    left_out = tuple(name for name in names if name not in table)
    if left_out:
        warnings.warn(InputWarning(left_out_text(path.name, left_out)), stacklevel=2)
    points, normals, properties = _split_normals(table)
    return PointCloud(points, normals, properties, "ply", notes=notes, left_out=left_out)


def left_out_text(name: str, left_out: tuple[str, ...]) -> str:
    """What a PLY read leaves out, in one line: its vertex list properties (plyfile reads each
    as an array a point), which no output holds, where every scalar property is written back.
    They were left out without a word."""
    listed = ", ".join(repr(property) for property in left_out)
    return (
        f"{name!r}: the vertex list properties {listed} are not in the outputs, which hold "
        "one value a point per property"
    )


#: the most bytes of an input's header notes a PLY output repeats: the dashboard reads a
#: result's header from its first 64 KiB
_NOTES_BYTES = 16 << 10


def _notes(comments: list[str], obj_info: list[str]) -> tuple[str, ...]:
    """A PLY header's comment and obj_info lines, less an earlier mslnet run's comment, up to
    ``_NOTES_BYTES`` of them (``PointCloud.notes``)."""
    lines = [f"comment {text}" for text in comments if not text.startswith("mslnet ")]
    lines += [f"obj_info {text}" for text in obj_info]
    kept, size = [], 0
    for line in lines:
        size += len(line) + 1
        if size > _NOTES_BYTES:
            break
        kept.append(line)
    return tuple(kept)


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
    points = np.asarray(cloud.coordinates(rows))
    if xyz_dtype is None:
        xyz_dtype = _lossless_xyz_dtype(points)
    columns: list[tuple[str, np.ndarray]] = [
        (axis, points[:, i].astype(xyz_dtype)) for i, axis in enumerate("xyz")
    ]
    written = _WRITTEN_NAMES | ({_VIEWER_FIELDS[viewer]} if viewer in _VIEWER_FIELDS else set())
    taken = set(written)
    for name, values in cloud.properties.items():
        if name not in written and np.ndim(values) == 1:
            columns.append((_ply_name(name, taken), _ply_values(np.asarray(values)[rows])))
    normals = np.asarray(detection.normals[rows], dtype=np.float32)
    columns += [(axis, normals[:, i]) for i, axis in enumerate(_NORMAL_NAMES)]
    sharpness = np.asarray(detection.sharpness[rows], dtype=np.float32)
    columns.append(("sharp", np.asarray(detection.labels[rows]).astype(np.uint8)))
    columns.append(("sharpness", sharpness))
    columns.append(("outlier", detection.outlier_flags(rows)))
    if viewer in _VIEWER_FIELDS:
        columns.append((_VIEWER_FIELDS[viewer], sharpness))
    dtype = np.dtype([(name, values.dtype.newbyteorder("<")) for name, values in columns])
    records = np.empty(len(points), dtype=dtype)
    for name, values in columns:
        records[name] = values
    return records


def _ply_xyz_dtype(cloud: PointCloud, chunk: int = 1 << 20) -> np.dtype:
    """float32 when every file coordinate survives the cast to it, else float64 (chunk by
    chunk)."""
    if cloud.frame is None and cloud.points.dtype == np.float32:
        return cloud.points.dtype
    for start in range(0, cloud.n_points, chunk):
        if _lossless_xyz_dtype(cloud.coordinates(slice(start, start + chunk))) == np.float64:
            return np.dtype(np.float64)
    return np.dtype(np.float32)


def _lossless_xyz_dtype(points: np.ndarray) -> np.dtype:
    """float32 when every coordinate of ``points`` survives the cast to it, else float64."""
    if points.dtype == np.float32:
        return points.dtype
    part = np.asarray(points, dtype=np.float64)
    return np.dtype(np.float32 if np.array_equal(part.astype(np.float32), part) else np.float64)


def _ply_name(name: str, taken: set[str]) -> str:
    """A property name a PLY header holds, not in ``taken`` (which it joins): one word of printable
    ASCII. A LAS extra-bytes name or a text header's column may hold blanks ("Pulse width", "C2C
    absolute distances"), which split the header's ``property`` line in two and left a file no
    PLY reader opens; each run of other characters becomes ``_``, and a name taken already gets
    ``_2``, ``_3``, ..."""
    word = re.sub(r"[^!-~]+", "_", name.strip()) or "property"
    candidate, copy = word, 1
    while candidate in taken:
        copy += 1
        candidate = f"{word}_{copy}"
    taken.add(candidate)
    return candidate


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
    xyz_dtype = _ply_xyz_dtype(cloud)
    records = ply_vertex_array(cloud, detection, viewer, slice(0, 1), xyz_dtype)  # the layout
    model = " ".join(f"{key}={value}" for key, value in detection.model.items())
    lines = [
        "ply",
        "format ascii 1.0" if ascii else "format binary_little_endian 1.0",
        # the input's notes, then ours: the last "threshold=" of a header is the one the
        # dashboard takes
        *(note.replace("\r", " ").replace("\n", " ") for note in cloud.notes),
        f"comment mslnet {mslcore.__version__} {model} threshold={detection.threshold:g} band={detection.band} min_feature_points={detection.min_feature_points} network_points={detection.network_points} tiles={detection.tiles}".replace(
            "\n", " "
        ),
        *(f"comment mslnet left out the vertex list property {name}" for name in cloud.left_out),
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
