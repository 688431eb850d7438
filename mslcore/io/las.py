"""LAS and LAZ in and out: the records read through laspy in chunks, and written back labeled.

Reading fills the coordinates (and normals) chunk by chunk, as float32 offsets on the file's
grid where they fit (``mslcore.io.cloud.LocalFrame``: 12 bytes a point, the file's values
given back exactly), else float64, and keeps only the header and the file's path
(``LasSource``); the other dimensions are read from the file when an output asks for them
(``LasDimensions``). Writing streams the input's records from that file again, chunk
by chunk, keeping its point format, scale, offset and every dimension, adding ``sharpness``
and ``outlier`` as extra bytes and classifying sharp points and outliers. So no copy of the
records is held through detection: a cloud costs its coordinates. The header is checked
against the file's size first (``mslcore.io.headers.las_header``), and a LAZ chunk table before
lazrs sees it (a corrupt one aborts the process there).
"""

from __future__ import annotations

import copy
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mslcore.errors import ErrorCode, InputError
from mslcore.io import headers
from mslcore.io.cloud import _NORMAL_NAMES, LocalFrame, PointCloud, _check_count
from mslcore.result import Detection

__all__ = ["LAS_NOISE_CLASS", "LAS_SHARP_CLASS", "LAS_SHARP_CLASS_LEGACY"]

#: LAS classification given to sharp points in point formats 6-10: the first "user definable"
#: class of LAS 1.4 R15 (64-255). Non-sharp points keep their own class.
LAS_SHARP_CLASS = 64

#: LAS classification given to outliers: ASPRS class 7, "low point (noise)", in every format.
LAS_NOISE_CLASS = 7

#: Point formats 0-5 hold 5-bit classes with no user-definable range: sharp points get 31, the
#: largest value the field holds, unless ``sharp_class`` says otherwise.
LAS_SHARP_CLASS_LEGACY = 31

#: the layers of a layered LAZ item (its type -> count): Point14, RGB14, RGBNIR14, Wavepacket14;
#: an extra-bytes item (Byte14) has one layer per byte
_LAZ_LAYERS = {10: 9, 11: 1, 12: 2, 13: 1}

CHUNK_POINTS = 1_000_000  # records read or written at once (34-67 MB of them)


class LasSource(NamedTuple):
    """Where a LAS/LAZ cloud was read from (``PointCloud.las``): its path, its
    ``laspy.LasHeader`` and the file's size then; the writer reads the records there again."""

    path: Path
    header: object
    size: int

    @property
    def point_format(self):
        return self.header.point_format


def _is_laz(path: Path) -> bool:
    """Whether a LAS file's point records are LAZ-compressed (point format id bit 6 or 7)."""
    with open(path, "rb") as stream:
        head = stream.read(105)
    return len(head) > 104 and bool(head[104] & 0xC0)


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
                ErrorCode.TRUNCATED,
            )
        stream.seek(table + 4)
        chunks = int.from_bytes(stream.read(4), "little")
    if chunks > min(count + 1, size):
        raise InputError(
            f"{path.name!r} is corrupt: its LAZ chunk table lists {chunks} chunks",
            ErrorCode.UNREADABLE,
        )
    for vlr in header.vlrs:
        if (
            getattr(vlr, "user_id", "") == "laszip encoded"
            and len(getattr(vlr, "record_data", b"")) >= 16
        ):
            chunk_size = int.from_bytes(vlr.record_data[12:16], "little")
            if chunk_size != 0xFFFFFFFF and chunk_size > 1 << 24:
                raise InputError(
                    f"{path.name!r} is corrupt: LAZ chunks of {chunk_size} points",
                    ErrorCode.UNREADABLE,
                )
            if count:
                _check_laz_layers(path, header.offset_to_point_data, vlr.record_data)


def _laz_items(record: bytes) -> list[tuple[int, int, int]]:
    """The (type, size, version) of each item a LASzip VLR's record lists."""
    n = int.from_bytes(record[32:34], "little")
    fields = np.frombuffer(record, dtype="<u2", count=3 * n, offset=34) if n else []
    return [tuple(int(v) for v in fields[3 * i : 3 * i + 3]) for i in range(n)]


def _check_laz_layers(path: Path, start: int, record: bytes) -> None:
    """Refuse a layered LAZ chunk (point formats 6-10) whose layer sizes add up to more bytes
    than the chunk table gives it: lazrs allocates each layer at the size the chunk declares
    and aborts the process when that fails, so a flipped size byte in a few-kB file would
    otherwise take gigabytes, or the process.

    A layered chunk holds its first point raw, its point count, one 4-byte size per layer
    (``_LAZ_LAYERS``; an extra-bytes item has one per byte), then the layers.
    """
    import lazrs

    if len(record) < 34 + 6 * int.from_bytes(record[32:34], "little"):
        raise InputError(
            f"{path.name!r} is corrupt: its LASzip record is cut", ErrorCode.UNREADABLE
        )
    items = _laz_items(record)
    if not items or any(version < 3 for _, _, version in items):
        return  # point-wise compression (formats 0-5): no layer sizes to believe
    first_point = sum(size for _, size, _ in items)
    layers = sum(_LAZ_LAYERS.get(kind, size) for kind, size, _ in items)
    with open(path, "rb") as stream:
        stream.seek(start)
        table = lazrs.read_chunk_table(stream, lazrs.LazVlr(record))
        offset = start + 8
        for _, chunk_bytes in table:
            stream.seek(offset + first_point + 4)
            sizes = np.frombuffer(stream.read(4 * layers), dtype="<u4")
            declared = first_point + 4 + 4 * layers + int(sizes.sum())
            if len(sizes) < layers or declared > chunk_bytes:
                raise InputError(
                    f"{path.name!r} is corrupt: a LAZ chunk of {chunk_bytes} bytes declares "
                    f"{declared} bytes of layers",
                    ErrorCode.UNREADABLE,
                )
            offset += chunk_bytes


def _read_las(path: Path, fmt: str) -> PointCloud:
    import laspy

    headers.las_header(path)  # VLR count, offsets and point count checked against the size
    compressed = _is_laz(path)
    with laspy.open(str(path), laz_backend=_backend(compressed)) as reader:
        header = reader.header
        count = int(header.point_count)
        _check_count(count, repr(path.name))
        if compressed:
            _check_laz_chunks(path, header, count)
        if not compressed:
            needed = header.offset_to_point_data + count * header.point_format.size
            if needed > path.stat().st_size:
                raise InputError(
                    f"{path.name!r} is truncated: its header promises {count} points",
                    ErrorCode.TRUNCATED,
                )
    frame = planned_frame(header)
    points, normals, normal_names = _read_coordinates(path, compressed, count, frame)
    if points is None:  # a record beyond the header's bounds: the file's own values, float64
        frame = None
        points, normals, normal_names = _read_coordinates(path, compressed, count, None)
    columns = {}  # property -> (dimension, element): extra bytes may hold 2 or 3 values a point
    for dimension in header.point_format.dimensions:
        if dimension.name in ("X", "Y", "Z", *normal_names):
            continue
        if dimension.num_elements == 1:
            columns[dimension.name] = (dimension.name, None)
        else:
            for element in range(dimension.num_elements):
                columns[f"{dimension.name}_{element}"] = (dimension.name, element)
    source = LasSource(path, copy.deepcopy(header), path.stat().st_size)
    cloud = PointCloud(points, normals, LasDimensions(source, columns, count), fmt, source)
    return cloud._replace(frame=frame)


def planned_frame(header) -> LocalFrame | None:
    """The frame that holds the header's bounding box as float32 offsets on the file's grid,
    centred on it; None where the box spans more than ``LocalFrame.MAX_STEPS`` steps either
    side of its centre (or the scales or bounds are not usable): such a file is read as
    float64 coordinates. ``header``: laspy's, or ``headers.las_header``'s (the inspection
    before a read)."""
    scale = np.asarray(header.scales, dtype=np.float64)
    offset = np.asarray(header.offsets, dtype=np.float64)
    with np.errstate(all="ignore"):
        low = (np.asarray(header.mins, dtype=np.float64) - offset) / scale
        high = (np.asarray(header.maxs, dtype=np.float64) - offset) / scale
    usable = np.isfinite(scale).all() and (scale > 0).all() and np.isfinite([low, high]).all()
    if not usable or (np.abs(low) > 2**31).any() or (np.abs(high) > 2**31).any():
        return None
    mid = np.rint((low + high) / 2).astype(np.int64)
    if (np.maximum(np.abs(low - mid), np.abs(high - mid)) > LocalFrame.MAX_STEPS - 1).any():
        return None
    return LocalFrame(scale, offset, mid)


def _read_coordinates(path: Path, compressed: bool, count: int, frame: LocalFrame | None):
    """The records' coordinates, chunk by chunk: float32 offsets in ``frame``, or the file's
    float64 values when ``frame`` is None; and the normals (float32, or None) with the names of
    the dimensions that held them. ``(None, None, ())`` when a record lies farther from the
    frame's centre than ``LocalFrame.MAX_STEPS`` (the header's bounds were wrong)."""
    import laspy

    with laspy.open(str(path), laz_backend=_backend(compressed)) as reader:
        present = set(reader.header.point_format.dimension_names)
        normal_names = next((names for names in _LAS_NORMALS if present.issuperset(names)), ())
        points = np.empty((count, 3), dtype=np.float64 if frame is None else np.float32)
        normals = np.empty((count, 3), dtype=np.float32) if normal_names else None
        done = 0
        for chunk in reader.chunk_iterator(CHUNK_POINTS):
            rows = slice(done, done + len(chunk))
            if rows.stop > count:
                break
            for axis, name in enumerate("xyz"):
                if frame is None:
                    points[rows, axis] = chunk[name]
                    continue
                steps = np.asarray(chunk[name.upper()], dtype=np.int64) - frame.mid[axis]
                if len(steps) and np.abs(steps).max() > LocalFrame.MAX_STEPS:
                    return None, None, ()
                points[rows, axis] = steps * frame.scale[axis]
            for axis, name in enumerate(normal_names):
                normals[rows, axis] = chunk[name]
            done = rows.stop
    if done != count:
        raise InputError(
            f"{path.name!r} is truncated: {done} of {count} points read", ErrorCode.TRUNCATED
        )
    return points, normals, normal_names


#: the triples of dimensions that hold a LAS file's normals, in the order they are looked for
_LAS_NORMALS = (
    _NORMAL_NAMES,
    ("NormalX", "NormalY", "NormalZ"),
    ("normal_x", "normal_y", "normal_z"),
)


class LasDimensions(Mapping):
    """A LAS/LAZ cloud's other dimensions (``PointCloud.properties``), name -> (n,) array, read
    from its file in one chunked pass when first asked for (a PLY output carries them), so
    that detection does not hold them.

    columns : property name -> (dimension, element): an extra-bytes array of 2 or 3 values a
        point (LAS 1.4's deprecated array types, laspy's ``"3f8"``) is one property per element,
        ``<name>_0``, ``<name>_1``, ...; element None for a dimension of one value.
    """

    def __init__(
        self, source: LasSource, columns: dict[str, tuple[str, int | None]], count: int
    ) -> None:
        self._source, self._columns, self._count = source, dict(columns), count
        self._names = list(columns)
        self._values: dict[str, np.ndarray] | None = None

    def __iter__(self):
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._names:
            raise KeyError(name)
        if self._values is None:
            self._values = self._read()
        return self._values[name]

    def _read(self) -> dict[str, np.ndarray]:
        import laspy

        path = _unchanged(self._source)
        values: dict[str, np.ndarray] = {}
        done = 0
        with laspy.open(str(path), laz_backend=_backend(_is_laz(path))) as reader:
            for chunk in reader.chunk_iterator(CHUNK_POINTS):
                rows = slice(done, min(done + len(chunk), self._count))
                for name, (dimension, element) in self._columns.items():
                    column = np.asarray(chunk[dimension])[: rows.stop - rows.start]
                    if element is not None:
                        column = column[:, element]
                    dtype = np.uint8 if column.dtype == bool else column.dtype
                    values.setdefault(name, np.empty(self._count, dtype=dtype))[rows] = column
                done = rows.stop
        if done != self._count:
            raise InputError(
                f"{path.name!r} changed after it was read; run again", ErrorCode.UNREADABLE
            )
        return values


def _unchanged(source: LasSource) -> Path:
    """The source's path, once its file is known to be the one read (same size)."""
    path = Path(source.path)
    if not path.is_file() or path.stat().st_size != source.size:
        raise InputError(
            f"{path.name!r} changed or went away after it was read; run the detection again",
            ErrorCode.UNREADABLE,
        )
    return path


def _backend(compressed: bool):
    import laspy

    return laspy.LazBackend.Lazrs if compressed else None


#: the user id of a Cloud Optimized Point Cloud's VLR and EVLR (COPC 1.0)
_COPC_USER_ID = "copc"

#: the extra-bytes dimensions the LAS writer adds: name -> (type, description)
_LAS_OUTPUTS = {
    "sharpness": (np.float32, "MSL-Net sharpness"),
    "outlier": (np.uint8, "MSL-Net stray point"),
}


#: the oldest LAS version laspy writes each point format in (LAS 1.1 defines 0-1, 1.2 2-3,
#: 1.3 4-5, 1.4 6-10; laspy writes no LAS 1.0)
_OLDEST_VERSION = {0: (1, 1), 1: (1, 1), 2: (1, 2), 3: (1, 2), 4: (1, 3), 5: (1, 3)}
_OLDEST_VERSION |= dict.fromkeys(range(6, 11), (1, 4))


#: laspy's name for the bytes of a record past its point format that no Extra Bytes VLR
#: describes (LAS allows them), read as one uint8 array
_UNREGISTERED = "ExtraBytes"


def _unregistered_bytes(header) -> dict[str, int]:
    """The dimensions the bytes no Extra Bytes VLR describes are written as: one uint8 each,
    ``ExtraBytes_<i>`` -> i (none where there are no such bytes).

    laspy writes them back as one undocumented array (data type 0), whose byte count the
    options field holds, and reads that count as option bits (scale, offset): a file with 14
    of them came out unreadable by laspy, and by mslnet ("len(scales) (3) is not the same as
    the number of elements (14)").
    """
    for dimension in header.point_format.extra_dimensions:
        if dimension.name == _UNREGISTERED and dimension.description.startswith("Un-registered"):
            return {f"{_UNREGISTERED}_{i}": i for i in range(dimension.num_elements)}
    return {}


def _labeled_header(header):
    """A copy of an input's header with the extra-bytes dimensions of ``_LAS_OUTPUTS``, less the
    records of a Cloud Optimized Point Cloud, in a version laspy writes.

    A LAS 1.0 input (or one whose version predates its point format: format 3 in a 1.1 header)
    was read, and its labeled file then failed in laspy's writer (FileVersionNotSupported,
    ``mslnet detect`` exit 1, a job ``internal``): it is written in the oldest version that
    holds its point format (``_OLDEST_VERSION``), whose header lays out the same fields (1.0's
    and 1.1's are 1.2's), so every record goes as it came.

    An input's own dimension of one of these names is reused where it holds our values as they
    are (a file mslnet wrote: the same type, one element, no scale or offset), else replaced: a
    ``sharpness`` of another tool stored as uint8, or scaled, would turn every probability in
    [0, 1) into 0.

    A COPC file's info VLR and hierarchy EVLR (user id "copc") locate its octree's chunks, which
    the labeled file's do not match (its records are longer): it is a plain LAS/LAZ of the same
    points in the same order. laspy refuses to write them anyway ("Writing COPC is not
    supported"), which failed every LAS/LAZ output of a COPC input.
    """
    import laspy

    header = copy.deepcopy(header)
    version = (header.version.major, header.version.minor)
    oldest = _OLDEST_VERSION[header.point_format.id]
    if version < oldest:
        header.version = laspy.header.Version(*oldest)
    for records in (header.vlrs, header.evlrs or []):
        records[:] = [record for record in records if record.user_id != _COPC_USER_ID]
    add = [
        laspy.ExtraBytesParams(name=name, type=np.uint8, description="undescribed byte")
        for name in _unregistered_bytes(header)
    ]
    if add:
        header.remove_extra_dim(_UNREGISTERED)
    present = {dimension.name: dimension for dimension in header.point_format.extra_dimensions}
    for name, (kind, description) in _LAS_OUTPUTS.items():
        own = present.get(name)
        if own is not None:
            if (
                own.num_elements == 1
                and own.scales is None
                and own.offsets is None
                and np.dtype(own.dtype) == np.dtype(kind)
            ):
                continue
            header.remove_extra_dim(name)
        add.append(laspy.ExtraBytesParams(name=name, type=kind, description=description))
    header.add_extra_dims(add)
    return header


def write_labeled_las(
    stream, source: LasSource, detection: Detection, sharp_class: int | None, *, compress: bool
) -> None:
    """Write the records of ``source`` to ``stream`` with ``sharpness`` and ``outlier`` (extra
    bytes), sharp points classified ``sharp_class`` and outliers ``LAS_NOISE_CLASS``, chunk by
    chunk as they are read again from the source file; its header, VLRs and (LAS 1.4) EVLRs
    kept, so its coordinate system (a WKT or GeoTIFF-keys record) goes with it."""
    import laspy

    legacy = source.header.point_format.id < 6
    largest = 31 if legacy else 255
    if sharp_class is None:
        sharp_class = LAS_SHARP_CLASS_LEGACY if legacy else LAS_SHARP_CLASS
    if not 0 <= int(sharp_class) <= largest:
        raise InputError(
            f"sharp_class must lie in [0, {largest}] for LAS point format {source.header.point_format.id}",
            ErrorCode.BAD_OPTION,
        )
    path = _unchanged(source)
    header = _labeled_header(source.header)
    unregistered = _unregistered_bytes(source.header)  # split into bytes of their own
    sharpness = np.asarray(detection.sharpness, dtype=np.float32)
    outlier = detection.outlier_flags()
    labels = np.asarray(detection.labels, dtype=bool)
    compressed = _is_laz(path)
    done, start = 0, stream.tell()
    with (
        laspy.open(str(path), laz_backend=_backend(compressed)) as reader,
        laspy.open(
            stream,
            mode="w",
            header=header,
            do_compress=compress,
            closefd=False,
            laz_backend=_backend(compress),
        ) as writer,
    ):
        for chunk in reader.chunk_iterator(CHUNK_POINTS):
            rows = slice(done, done + len(chunk))
            if rows.stop > len(labels):
                break
            out = laspy.ScaleAwarePointRecord.zeros(len(chunk), header=header)
            for field in out.array.dtype.names:  # the raw records, bit fields packed
                if field in chunk.array.dtype.names:
                    out.array[field] = chunk.array[field]
            for field, element in unregistered.items():
                column = chunk.array[_UNREGISTERED]
                out.array[field] = column.reshape(len(column), -1)[:, element]
            out["sharpness"] = sharpness[rows]
            out["outlier"] = outlier[rows]
            classification = np.asarray(chunk.classification).copy()
            classification[labels[rows]] = sharp_class
            classification[outlier[rows].astype(bool)] = LAS_NOISE_CLASS
            out.classification = classification
            writer.write_points(out)
            done = rows.stop
        if header.evlrs and header.version.minor >= 4:  # a CRS, waveforms: after the points
            writer.write_evlrs(header.evlrs)  # laspy's chunked writer leaves them out otherwise
    if done != len(labels):
        raise InputError(
            f"{path.name!r} changed after it was read ({done} of {len(labels)} points); run "
            "the detection again",
            ErrorCode.UNREADABLE,
        )
    _write_legacy_counts(stream, start, writer.header)


#: where a LAS header holds the legacy point count (uint32), then the legacy counts by return
_LEGACY_COUNTS = struct.Struct("<I5I")
_LEGACY_COUNTS_AT = 107


def _write_legacy_counts(stream, start: int, header) -> None:
    """Fill the legacy point counts of a LAS 1.4 file of point format 0-5 written at ``start``.

    LAS 1.4 R15 (2.2, "Legacy Number of Point Records") asks such a file, of fewer than 2^32
    points, to give its count and its first five returns' counts in the 32-bit fields of LAS
    1.0-1.3 too, which readers of those versions read; laspy writes 0 there for every 1.4 file,
    so they saw an empty file. Formats 6-10 keep 0, as the standard asks.
    """
    counts = [int(header.point_count), *(int(c) for c in header.number_of_points_by_return[:5])]
    if header.version.minor < 4 or header.point_format.id >= 6 or max(counts) > 0xFFFFFFFF:
        return
    end = stream.tell()
    stream.seek(start + _LEGACY_COUNTS_AT)
    stream.write(_LEGACY_COUNTS.pack(*counts))
    stream.seek(end)
