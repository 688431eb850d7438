"""E57 scanner files in: every scan's points, posed and merged into one cloud, with intensity
and colour.

An E57 file (ASTM E2807) holds an XML tree and binary sections: a list ``data3D`` of scans, each
with its points in its own frame and a ``pose`` (a unit quaternion and a translation) to the
file's frame, and a list ``images2D`` of photographs. Terrestrial scanners write one scan per
station, so a building is tens of scans that only line up once each pose is applied; this module
applies them and merges the scans, in file order, into the one cloud the detector wants. The
file's points are read with libE57Format (through pye57's bindings), chunk by chunk into
arrays sized once from the counts the XML declares, so memory stays at the merged cloud plus one
chunk's buffers whatever the number of scans.

Validation at the door, as for the other formats (``mslcore.io``): the 48-byte file header is
checked against the file's size before libE57 opens it (``mslcore.io.e57_file``: a cut file is
"truncated", never a traceback), every scan's declared count against ``max_points`` and, at
the fewest bits its fields can be packed in, against the file's size, before anything is
allocated. libE57 checks a
CRC on every 1 KiB page it reads, so a corrupt body fails with "checksum mismatch" where it
lies. Every problem raises ``InputError`` with a one-line message.

This module imports no torch and leaves ``PointCloud`` to ``mslcore.io`` (which imports this
module): it answers plain arrays.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mslcore.errors import ErrorCode, InputError, too_many_points
from mslcore.io.e57_file import SIGNATURE, check_file

__all__ = ["E57Cloud", "E57Info", "SIGNATURE", "inspect_e57", "read_e57"]

#: points read from a scan at a time: their buffers and temporaries take about 16 MB beside the
#: merged cloud (1 << 20 of them: 100 MB, and no faster).
CHUNK_POINTS = 1 << 16

_CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
_SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
#: the E57 surface-normals extension (CloudCompare, Leica Cyclone write it).
_NORMALS = ("nor:normalX", "nor:normalY", "nor:normalZ")
#: E57 field -> property name (PLY's names, so viewers show the colours).
_PROPERTIES = {
    "intensity": "intensity",
    "colorRed": "red",
    "colorGreen": "green",
    "colorBlue": "blue",
}


class _Scan(NamedTuple):
    """One ``data3D`` entry as its XML declares it."""

    index: int
    node: object  # libe57.StructureNode
    count: int
    coordinates: tuple[str, str, str]  # _CARTESIAN or _SPHERICAL
    invalid: str | None  # the cartesianInvalidState / sphericalInvalidState field, if any
    fields: dict[str, np.dtype]  # E57 field -> dtype read into (properties and normals)
    rotation: np.ndarray | None  # (3, 3), None for no rotation
    translation: np.ndarray | None  # (3,), None for none


class E57Info(NamedTuple):
    """What an E57 file declares, from its header and XML alone.

    n_points : the records of all scans (an upper bound on the points read: invalid ones,
        e.g. the no-return cells of a scanner's grid, are dropped by ``read_e57``).
    n_scans : the ``data3D`` entries.
    n_images : the ``images2D`` entries.
    has_normals : whether every scan with points has the surface-normals extension's fields.
    """

    n_points: int
    n_scans: int
    n_images: int
    has_normals: bool


class E57Cloud(NamedTuple):
    """The merged scans of an E57 file.

    points : (n, 3) float64, in the file's frame (each scan's pose applied), scan after scan.
    normals : (n, 3) float32 rotated by each scan's pose, or None (see ``E57Info.has_normals``).
    properties : name -> (n,) array: "intensity" float32, "red" "green" "blue" uint8 (uint16
        when a scan declares colours above 255), when any scan has them (0 for the points of
        scans without), and "scan" (uint16) the ``data3D`` index each point came from.
        Per-point ``isColorInvalid`` / ``isIntensityInvalid`` flags are not applied: the values
        are kept as stored.
    """

    points: np.ndarray
    normals: np.ndarray | None
    properties: dict[str, np.ndarray]


def inspect_e57(path: Path, max_points: int) -> E57Info:
    """Check an E57 file's header and XML and say what it declares, without reading points.

    Parameters
    ----------
    path : Path
        The file.
    max_points : int
        The most points accepted, summed over the scans.

    Returns
    -------
    E57Info

    Raises ``InputError``: "truncated" (the file is shorter than its header says, or too short
    for the points it declares), "unreadable" (not E57, a bad checksum, a malformed XML tree),
    "too_large" (more than ``max_points`` points, or an XML section over ``MAX_XML_BYTES``),
    "empty" (no 3-D points: images only, no scans or empty scans).
    """
    with _open(path) as image:
        scans, images = _scans(image, path, max_points)
        return _info(scans, images, path)


def read_e57(path: Path, max_points: int, chunk: int = CHUNK_POINTS) -> E57Cloud:
    """Read every scan of an E57 file, apply its pose and merge them in file order.

    Parameters
    ----------
    path : Path
        The file.
    max_points : int
        The most points accepted, summed over the scans (checked before anything is read).
    chunk : int
        Points read at a time.

    Returns
    -------
    E57Cloud
        Cartesian scans are taken as they are, spherical ones (range, azimuth, elevation)
        converted; records flagged invalid (``cartesianInvalidState`` or
        ``sphericalInvalidState`` not 0: no return, or a direction only) are dropped.

    Raises ``InputError`` as ``inspect_e57`` does, and "unreadable" or "truncated" for a body
    that does not match its XML; "empty" when every record is flagged invalid.
    """
    with _open(path) as image:
        scans, images = _scans(image, path, max_points)
        info = _info(scans, images, path)
        capacity = info.n_points
        dtypes = _merged_dtypes(scans)
        points = np.empty((capacity, 3), dtype=np.float64)
        normals = np.empty((capacity, 3), dtype=np.float32) if info.has_normals else None
        properties = {name: np.zeros(capacity, dtype) for name, dtype in dtypes.items()}
        properties["scan"] = np.empty(capacity, np.uint16 if len(scans) <= 1 << 16 else np.uint32)
        filled = 0
        for scan in scans:
            if scan.count == 0:
                continue
            start = filled
            for xyz, normal, values in _read_scan(image, path, scan, min(chunk, scan.count)):
                stop = filled + len(xyz)
                points[filled:stop] = xyz
                if normals is not None:
                    normals[filled:stop] = normal
                for field, column in values.items():
                    properties[_PROPERTIES[field]][filled:stop] = column
                filled = stop
            properties["scan"][start:filled] = scan.index
    if filled == 0:
        raise InputError(
            f"all {capacity} points of {path.name!r} are flagged invalid (no return)",
            ErrorCode.EMPTY,
        )
    if filled < capacity:  # shrink in place: no second copy of the cloud
        points.resize((filled, 3), refcheck=False)
        if normals is not None:
            normals.resize((filled, 3), refcheck=False)
        for values in properties.values():
            values.resize(filled, refcheck=False)
    return E57Cloud(points, normals, properties)


# --------------------------------------------------------------------------------- the file


def _error(path: Path, error: Exception) -> InputError:
    """An ``InputError`` from a libE57 exception, whose text runs to a page of debug lines."""
    first = (str(error).strip().splitlines() or [type(error).__name__])[0]
    code = ErrorCode.TRUNCATED if "ErrorBadFileLength" in first else ErrorCode.UNREADABLE
    reason = re.sub(r"\s*\(Error\w+\)$", "", first)[:200]
    return InputError(f"cannot read {path.name!r} as e57: {reason}", code)


@contextmanager
def _open(path: Path) -> Iterator[object]:
    """The libE57 ``ImageFile`` of a checked file, closed on leaving; libE57 errors mapped."""
    from pye57 import libe57

    check_file(path)
    try:
        image = libe57.ImageFile(str(path), "r")
    except libe57.E57Exception as error:
        raise _error(path, error) from None
    try:
        yield image
    except libe57.E57Exception as error:
        raise _error(path, error) from None
    finally:
        image.close()


def _scans(image, path: Path, max_points: int) -> tuple[list[_Scan], int]:
    """Every ``data3D`` entry's declaration, the counts checked; and the number of images."""
    from pye57 import libe57

    root = image.root()
    images = len(root["images2D"]) if root.isDefined("images2D") else 0
    data3d = root["data3D"] if root.isDefined("data3D") else []
    scans, bits = [], 0
    for index in range(len(data3d)):
        node = data3d[index]
        if not isinstance(node, libe57.StructureNode) or not node.isDefined("points"):
            raise InputError(
                f"scan {index} of {path.name!r} has no points node", ErrorCode.UNREADABLE
            )
        records = node["points"]
        if not isinstance(records, libe57.CompressedVectorNode):
            raise InputError(
                f"scan {index} of {path.name!r}: points is not a list", ErrorCode.UNREADABLE
            )
        prototype = _fields(libe57.StructureNode(records.prototype()))
        count = int(records.childCount())
        if count < 0:
            raise InputError(
                f"scan {index} of {path.name!r} declares {count} points", ErrorCode.UNREADABLE
            )
        scan = _declared(index, node, count, prototype, path)
        scans.append(scan)
        bits += scan.count * sum(width for width, _ in prototype.values())
        total = sum(scan.count for scan in scans)
        if total > max_points:
            first = "its first scan" if index == 0 else f"its first {index + 1} scans"
            raise too_many_points(f"{path.name!r} ({first})", total, max_points)
    if bits // 8 > path.stat().st_size:
        raise InputError(
            f"{path.name!r} is truncated: too short for the "
            f"{sum(scan.count for scan in scans)} points it declares",
            ErrorCode.TRUNCATED,
        )
    return scans, images


def _info(scans: list[_Scan], images: int, path: Path) -> E57Info:
    n_points = sum(scan.count for scan in scans)
    if n_points == 0:
        detail = (
            f"{images} image{'s' if images > 1 else ''} only"
            if images
            else "no scans"
            if not scans
            else f"{len(scans)} empty scan{'s' if len(scans) > 1 else ''}"
        )
        raise InputError(
            f"{path.name!r} holds no 3-D points ({detail}); export the scans as points",
            ErrorCode.EMPTY,
        )
    with_points = [scan for scan in scans if scan.count]
    has_normals = all(all(f in scan.fields for f in _NORMALS) for scan in with_points)
    return E57Info(n_points, len(scans), images, has_normals)


def _fields(prototype) -> dict[str, tuple[int, np.dtype]]:
    """A scan's point fields: name -> (the fewest bits a record of it packs into, the dtype
    that holds its values)."""
    from pye57 import libe57

    fields = {}
    for i in range(prototype.childCount()):
        node = prototype.get(i)
        kind = node.type()
        if kind == libe57.E57_FLOAT:
            single = libe57.FloatNode(node).precision() == libe57.E57_SINGLE
            fields[node.elementName()] = (32 if single else 64, np.dtype(np.float32))
        elif kind in (libe57.E57_INTEGER, libe57.E57_SCALED_INTEGER):
            scaled = kind == libe57.E57_SCALED_INTEGER
            typed = (libe57.ScaledIntegerNode if scaled else libe57.IntegerNode)(node)
            low, high = int(typed.minimum()), int(typed.maximum())
            if scaled or low < 0 or high > 0xFFFF:
                dtype = np.dtype(np.float32)
            else:
                dtype = np.dtype(np.uint8 if high <= 0xFF else np.uint16)
            fields[node.elementName()] = (max(high - low, 0).bit_length(), dtype)
        else:  # strings: no lower bound on their size
            fields[node.elementName()] = (0, np.dtype(np.float32))
    return fields


def _declared(index: int, node, count: int, prototype: dict, path: Path) -> _Scan:
    if all(name in prototype for name in _CARTESIAN):
        coordinates, invalid = _CARTESIAN, "cartesianInvalidState"
    elif all(name in prototype for name in _SPHERICAL):
        coordinates, invalid = _SPHERICAL, "sphericalInvalidState"
    else:
        raise InputError(
            f"scan {index} of {path.name!r} has neither cartesian nor spherical coordinates",
            ErrorCode.BAD_SHAPE,
        )
    fields = {name: prototype[name][1] for name in (*_PROPERTIES, *_NORMALS) if name in prototype}
    if "intensity" in fields:
        fields["intensity"] = np.dtype(np.float32)
    rotation = translation = None
    if node.isDefined("pose"):
        what = f"scan {index} of {path.name!r}: its pose"
        quaternion = _pose_part(node["pose"], "rotation", "wxyz", what)
        rotation = None if quaternion is None else _rotation(quaternion, what)
        translation = _pose_part(node["pose"], "translation", "xyz", what)
    return _Scan(
        index,
        node,
        count,
        coordinates,
        invalid if invalid in prototype else None,
        fields,
        rotation,
        translation,
    )


def _pose_part(pose, part: str, axes: str, what: str) -> np.ndarray | None:
    """A pose's rotation (w, x, y, z) or translation (x, y, z), None when it has none."""
    if not pose.isDefined(part):
        return None
    node = pose[part]
    if not all(node.isDefined(axis) for axis in axes):
        raise InputError(f"{what} {part} lacks one of {', '.join(axes)}", ErrorCode.UNREADABLE)
    try:
        values = np.array([float(node[axis].value()) for axis in axes])
    except (AttributeError, TypeError, ValueError):
        raise InputError(f"{what} {part} is not numbers", ErrorCode.UNREADABLE) from None
    if not np.isfinite(values).all():
        raise InputError(f"{what} {part} is not finite", ErrorCode.NON_FINITE)
    return values


def _rotation(quaternion: np.ndarray, what: str) -> np.ndarray:
    """The rotation matrix of a (w, x, y, z) quaternion, normalised (E57 asks for unit ones)."""
    peak = float(np.abs(quaternion).max())
    if peak == 0.0 or peak * float(np.linalg.norm(quaternion / peak)) < 1e-12:
        raise InputError(
            f"{what} rotation {quaternion.tolist()} is not a unit quaternion", ErrorCode.UNREADABLE
        )
    unit = quaternion / peak  # scaled first: the norm of (1e308, 1e308, 0, 0) overflows
    w, x, y, z = unit / np.linalg.norm(unit)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _merged_dtypes(scans: list[_Scan]) -> dict[str, np.dtype]:
    """Property name -> the one dtype holding every scan's values of it."""
    dtypes: dict[str, np.dtype] = {}
    for scan in scans:
        for field, dtype in scan.fields.items():
            if field in _PROPERTIES:
                name = _PROPERTIES[field]
                dtype = np.float32 if name == "intensity" else dtype
                dtypes[name] = np.result_type(dtypes.get(name, dtype), dtype)
    return dtypes


# --------------------------------------------------------------------------------- the points


def _read_scan(
    image, path: Path, scan: _Scan, chunk: int
) -> Iterator[tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]]:
    """A scan's valid points in its file's frame, ``chunk`` records at a time: (xyz (m, 3)
    float64, normals (m, 3) float32 or None, E57 field -> (m,) values)."""
    from pye57 import libe57

    arrays = {name: np.empty(chunk, np.float64) for name in scan.coordinates}
    arrays.update({name: np.empty(chunk, dtype) for name, dtype in scan.fields.items()})
    if scan.invalid is not None:
        arrays[scan.invalid] = np.empty(chunk, np.int16)  # 0, 1 or 2
    buffers = libe57.VectorSourceDestBuffer()
    for name, array in arrays.items():
        buffers.append(libe57.SourceDestBuffer(image, name, array, chunk, True, True))
    reader = scan.node["points"].reader(buffers)
    done = 0
    try:
        while (read := reader.read()) > 0:
            done += read
            if done > scan.count:
                break
            keep = slice(0, read) if scan.invalid is None else arrays[scan.invalid][:read] == 0
            xyz = np.column_stack([arrays[name][:read][keep] for name in scan.coordinates])
            if scan.coordinates == _SPHERICAL:
                xyz = _cartesian(xyz)
            normals = None
            if all(name in arrays for name in _NORMALS):
                normals = np.column_stack([arrays[name][:read][keep] for name in _NORMALS])
            if scan.rotation is not None:
                xyz = xyz @ scan.rotation.T
                if normals is not None:
                    normals = normals @ scan.rotation.T.astype(np.float32)
            if scan.translation is not None:
                xyz += scan.translation
            values = {name: arrays[name][:read][keep] for name in _PROPERTIES if name in arrays}
            yield xyz, normals, values
    finally:
        reader.close()
    if done != scan.count:
        raise InputError(
            f"{path.name!r} is truncated or corrupt: scan {scan.index} holds {done} of the "
            f"{scan.count} points it declares",
            ErrorCode.TRUNCATED,
        )


def _cartesian(rae: np.ndarray) -> np.ndarray:
    """(range, azimuth, elevation) in metres and radians -> (x, y, z) (ASTM E2807 4.5.3)."""
    distance, azimuth, elevation = rae.T
    flat = distance * np.cos(elevation)
    return np.column_stack(
        [flat * np.cos(azimuth), flat * np.sin(azimuth), distance * np.sin(elevation)]
    )
