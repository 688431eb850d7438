"""What a file's header declares, checked against the file's size before anything is allocated.

A reader that trusts a header allocates what the header claims: a 227-byte LAS file that
declares 0xFFFFFFFF variable-length records keeps laspy reading records for ever, an NPY header
can claim terabytes, a zip member can claim any uncompressed size. Every function here reads a
bounded number of bytes (a header, a record directory) and raises ``InputError`` with a one-line
reason when a count, offset or size cannot hold for a file of this size: "unreadable" (not this
format, or inconsistent), "truncated" (the file is shorter than its header says) or "too_large"
(more records than any real file holds). ``mslcore.io`` runs them before parsing, and the API
runs them alone to inspect uploads without parsing them.

No torch, no laspy, no plyfile: the standard library and numpy's NPY header parser.
"""

from __future__ import annotations

import io
import struct
import zipfile
from pathlib import Path
from typing import IO, NamedTuple

import numpy as np

from mslcore.errors import ErrorCode, InputError, too_many_points

# ------------------------------------------------------------------------------------------- LAS

#: bytes of the fixed LAS header by minor version (1.0-1.2, 1.3, 1.4, 1.5).
LAS_HEADER_SIZES = {0: 227, 1: 227, 2: 227, 3: 235, 4: 375, 5: 393}
#: smallest point record per point data format (LAS 1.4 R15, table 7 and following).
LAS_RECORD_SIZES = {0: 20, 1: 28, 2: 26, 3: 34, 4: 57, 5: 63, 6: 30, 7: 36, 8: 38, 9: 59, 10: 67}
#: the fixed part of a variable-length record and of an extended one.
VLR_HEADER_BYTES, EVLR_HEADER_BYTES = 54, 60
#: more (E)VLRs than any real file carries (they hold projections, extra-bytes descriptions and
#: the like; a handful per file). Each becomes a Python object in laspy, ten times its bytes.
MAX_VLRS = 65_535
#: LAZ codes a point in no less than about 1/140 of a byte even when every point is the same
#: (1M identical points of format 0 compress to 7.1 kB); a LAZ file that declares more points
#: per compressed byte than this is lying, and lazrs would allocate them all first.
LAZ_MAX_POINTS_PER_BYTE = 256
#: extra-bytes descriptors read (192 bytes each); a point record holds at most 65535 bytes
MAX_EXTRA_DIMS = 4096


class LasHeader(NamedTuple):
    """The counts of a LAS/LAZ header, each already checked against the file's size.

    point_format : 0-10 (the compression bits masked off); compressed : LAZ (bit 6 or 7 set).
    extra_dims : names of the extra-bytes dimensions (from the LASF_Spec record 4 descriptors).
    scales, offsets, mins, maxs : (x, y, z) of the grid and the bounding box, as declared.
    """

    version: tuple[int, int]
    header_size: int
    offset_to_point_data: int
    n_vlrs: int
    point_format: int
    compressed: bool
    record_length: int
    point_count: int
    n_evlrs: int
    start_of_first_evlr: int
    extra_dims: tuple[str, ...]
    scales: tuple[float, float, float]
    offsets: tuple[float, float, float]
    mins: tuple[float, float, float]
    maxs: tuple[float, float, float]


def _u(data: bytes, offset: int, size: int) -> int:
    return int.from_bytes(data[offset : offset + size], "little")


def las_header(path: Path) -> LasHeader:
    """Read and check a LAS/LAZ header and its (E)VLR directory, without reading points.

    Checks: the signature and version; header size within the file and not below its version's;
    offset to the point data past the header and within the file; the number of VLRs (each one's
    54-byte header and data must fit between the header and the point data); the point format
    and record length; point count x record length within the point data (uncompressed) or at
    most ``LAZ_MAX_POINTS_PER_BYTE`` points per byte (LAZ); the EVLRs of LAS 1.4 within the file.
    """
    name = path.name
    size = path.stat().st_size
    with open(path, "rb") as stream:
        head = stream.read(LAS_HEADER_SIZES[5])
        if len(head) < LAS_HEADER_SIZES[0] or not head.startswith(b"LASF"):
            raise InputError(
                f"{name!r} is not a LAS file (no 227-byte LASF header)", ErrorCode.UNREADABLE
            )
        version = (head[24], head[25])
        if version[0] != 1 or version[1] not in LAS_HEADER_SIZES:
            raise InputError(
                f"{name!r}: unknown LAS version {version[0]}.{version[1]}", ErrorCode.UNREADABLE
            )
        header_size = _u(head, 94, 2)
        offset = _u(head, 96, 4)
        n_vlrs = _u(head, 100, 4)
        format_byte = head[104]
        record_length = _u(head, 105, 2)
        point_count = _u(head, 107, 4)
        if not LAS_HEADER_SIZES[version[1]] <= header_size <= size:
            raise InputError(
                f"{name!r}: a LAS {version[0]}.{version[1]} header of {header_size} bytes in a "
                f"file of {size}",
                ErrorCode.UNREADABLE,
            )
        if len(head) < LAS_HEADER_SIZES[version[1]]:
            raise InputError(f"{name!r} is truncated inside its LAS header", ErrorCode.TRUNCATED)
        n_evlrs = start_evlr = 0
        if version[1] >= 4:
            start_evlr = _u(head, 235, 8)
            n_evlrs = _u(head, 243, 4)
            point_count = _u(head, 247, 8)
        if not header_size <= offset <= size:
            raise InputError(
                f"{name!r}: its point data would start at byte {offset} (header {header_size} "
                f"bytes, file {size})",
                ErrorCode.TRUNCATED if offset > size else ErrorCode.UNREADABLE,
            )
        point_format = format_byte & 0x3F
        compressed = bool(format_byte & 0xC0)
        if point_format not in LAS_RECORD_SIZES:
            raise InputError(
                f"{name!r}: unknown LAS point format {point_format}", ErrorCode.UNREADABLE
            )
        if record_length < LAS_RECORD_SIZES[point_format]:
            raise InputError(
                f"{name!r}: point records of {record_length} bytes are too short for point "
                f"format {point_format} (at least {LAS_RECORD_SIZES[point_format]})",
                ErrorCode.UNREADABLE,
            )
        if n_vlrs > min(MAX_VLRS, (offset - header_size) // VLR_HEADER_BYTES):
            raise InputError(
                f"{name!r}: its header declares {n_vlrs} variable-length records, more than fit "
                f"in the {offset - header_size} bytes before its points",
                ErrorCode.UNREADABLE,
            )
        extra = _walk_records(stream, name, header_size, n_vlrs, offset, VLR_HEADER_BYTES)
        if n_evlrs and not offset <= start_evlr <= size:
            raise InputError(
                f"{name!r}: its extended records would start at byte {start_evlr} (points at "
                f"{offset}, file {size})",
                ErrorCode.UNREADABLE,
            )
        body = (start_evlr if n_evlrs else size) - offset  # the points end where EVLRs begin
        if compressed:
            if point_count > body * LAZ_MAX_POINTS_PER_BYTE:
                raise InputError(
                    f"{name!r}: its header declares {point_count} points in {body} compressed "
                    "bytes",
                    ErrorCode.TRUNCATED,
                )
        elif point_count * record_length > body:
            raise InputError(
                f"{name!r} is truncated: its header promises {point_count} points of "
                f"{record_length} bytes, {body} bytes hold them",
                ErrorCode.TRUNCATED,
            )
        elif point_count == 0 and body >= record_length:
            raise InputError(
                _uncounted_records(name, version, header_size, body, record_length),
                ErrorCode.UNREADABLE,
            )
        if n_evlrs:
            if n_evlrs > min(MAX_VLRS, (size - start_evlr) // EVLR_HEADER_BYTES):
                raise InputError(
                    f"{name!r}: its header declares {n_evlrs} extended records at byte "
                    f"{start_evlr} of {size}",
                    ErrorCode.UNREADABLE,
                )
            extra += _walk_records(stream, name, start_evlr, n_evlrs, size, EVLR_HEADER_BYTES)
    return LasHeader(
        version,
        header_size,
        offset,
        n_vlrs,
        point_format,
        compressed,
        record_length,
        point_count,
        n_evlrs,
        start_evlr,
        tuple(extra),
        *_las_box(head),
    )


def _uncounted_records(name, version, header_size, body: int, record_length: int) -> str:
    """Why a LAS header of 0 points over bytes of point records is refused: its count is not
    the file's (a LAS 1.4 file whose version bytes say 1.0 keeps its count where 1.0 has
    none, and read as 0 points, too_few_points). Names the later version whose header size
    it has, where it has one."""
    own = LAS_HEADER_SIZES[version[1]]
    later = [m for m, size in LAS_HEADER_SIZES.items() if size == header_size != own]
    hint = f"; its header is {header_size} bytes, a LAS 1.{later[0]} header's" if later else ""
    return (
        f"{name!r}: its LAS {version[0]}.{version[1]} header declares 0 points, but the {body} "
        f"bytes after its offset hold {body // record_length} records of {record_length} "
        f"bytes{hint}"
    )


def _las_box(head: bytes):
    """(scales, offsets, mins, maxs) of a LAS header: 12 doubles from byte 131, the maxima
    before the minima, axis by axis."""
    values = struct.unpack_from("<12d", head, 131)
    scales, offsets, box = values[0:3], values[3:6], values[6:12]
    return scales, offsets, box[1::2], box[0::2]


def _walk_records(
    stream: IO[bytes], name: str, start: int, count: int, end: int, fixed: int
) -> list[str]:
    """Follow ``count`` (E)VLRs from ``start``: each must end by ``end``. Returns extra-dim names."""
    extra: list[str] = []
    position = start
    # reserved (2), user id (16), record id (2), then the record's length: 2 bytes, 8 for EVLRs
    length_size = 2 if fixed == VLR_HEADER_BYTES else 8
    for index in range(count):
        stream.seek(position)
        record = stream.read(fixed)
        length = _u(record, 20, length_size) if len(record) == fixed else 0
        if len(record) < fixed or position + fixed + length > end:
            raise InputError(
                f"{name!r}: record {index + 1} of {count} runs past byte {end}",
                ErrorCode.TRUNCATED if len(record) < fixed else ErrorCode.UNREADABLE,
            )
        user_id = record[2:18].split(b"\0", 1)[0]
        if user_id == b"LASF_Spec" and _u(record, 18, 2) == 4:  # extra-bytes descriptors
            data = stream.read(min(length, 192 * MAX_EXTRA_DIMS))
            for at in range(0, len(data) - 191, 192):
                extra.append(data[at + 4 : at + 36].split(b"\0", 1)[0].decode("ascii", "replace"))
        position += fixed + length
    return extra


# ------------------------------------------------------------------------------------------- PLY

#: PLY scalar types and their sizes in bytes (both spellings of the specification).
PLY_SIZES = {
    "char": 1,
    "uchar": 1,
    "short": 2,
    "ushort": 2,
    "int": 4,
    "uint": 4,
    "float": 4,
    "double": 8,
    "int8": 1,
    "uint8": 1,
    "int16": 2,
    "uint16": 2,
    "int32": 4,
    "uint32": 4,
    "float32": 4,
    "float64": 8,
}
PLY_HEADER_LIMIT = 1 << 20


class PlyElement(NamedTuple):
    """One element of a PLY header: its name, row count, properties and smallest row in bytes,
    and each property's type ("float", "double", ...; "list" for a list)."""

    name: str
    count: int
    properties: tuple[str, ...]
    row_bytes: int
    types: tuple[str, ...]


class PlyHeader(NamedTuple):
    """A PLY header: its format, elements and bytes; ``ascii``: whether every byte of it is ASCII
    (plyfile decodes it as ASCII: ``mslcore.io.ply`` maps the others first)."""

    encoding: str
    elements: tuple[PlyElement, ...]
    header_bytes: int
    ascii: bool

    def element(self, name: str) -> PlyElement | None:
        return next((element for element in self.elements if element.name == name), None)


def ply_header(path: Path) -> PlyHeader:
    """Parse a PLY header (within its first MiB) and check its element counts against the file.

    Each row takes at least its properties' bytes (binary; a list at least its count's) or two
    bytes per property (ascii: a digit and a separator), and at least one byte in any case, so
    the rows an element declares must fit in what follows the header.
    """
    name = path.name
    size = path.stat().st_size
    with open(path, "rb") as stream:
        head = stream.read(PLY_HEADER_LIMIT)
    if not head.startswith((b"ply\n", b"ply\r\n")):
        raise InputError(f"{name!r} is not a PLY file (no 'ply' line first)", ErrorCode.UNREADABLE)
    end = head.find(b"end_header")
    if end < 0:
        raise InputError(
            f"{name!r} is not a PLY file: no end_header in its first MiB", ErrorCode.UNREADABLE
        )
    end = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(head)
    encoding, elements = None, []
    for raw in head[:end].decode("ascii", "replace").splitlines():
        words = raw.split()
        if not words:
            continue
        if words[0] == "format" and len(words) > 1:
            encoding = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise InputError(
                    f"{name!r}: bad PLY element line {raw.strip()[:60]!r}", ErrorCode.UNREADABLE
                )
            elements.append([words[1], int(words[2]), [], 0, []])
        elif words[0] == "property":
            if not elements:
                raise InputError(
                    f"{name!r}: a PLY property before any element", ErrorCode.UNREADABLE
                )
            is_list = len(words) >= 2 and words[1] == "list"
            kind = words[2] if is_list and len(words) == 5 else words[1] if len(words) == 3 else ""
            if kind not in PLY_SIZES or (is_list and words[3] not in PLY_SIZES):
                raise InputError(
                    f"{name!r}: bad PLY property line {raw.strip()[:60]!r}", ErrorCode.UNREADABLE
                )
            elements[-1][2].append(words[-1])
            elements[-1][4].append("list" if is_list else kind)
            elements[-1][3] += 2 if encoding == "ascii" else PLY_SIZES[kind]
    if encoding not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{name!r}: unknown PLY format {encoding!r}", ErrorCode.UNREADABLE)
    body = size - end + (1 if encoding == "ascii" else 0)  # the last ascii row may lack "\n"
    needed = 0
    for element, count, _, row, _ in elements:
        needed += count * max(row, 1)
        if needed > body:
            raise InputError(
                f"{name!r} is truncated: its header promises {count} {element} rows, more "
                f"than the {body} bytes after it hold",
                ErrorCode.TRUNCATED,
            )
    return PlyHeader(
        encoding,
        tuple(
            PlyElement(e, count, tuple(props), row, tuple(types))
            for e, count, props, row, types in elements
        ),
        end,
        head[:end].isascii(),
    )


# ------------------------------------------------------------------------------------- NPY / NPZ

#: a member compressed more than deflate can (about 1032 : 1) was not written by numpy.
MAX_COMPRESSION_RATIO = 1100
#: arrays an .npz file may hold (numpy writes one member per array; ours need two).
MAX_NPZ_MEMBERS = 256


class NpyHeader(NamedTuple):
    """An NPY header: shape, dtype, and the bytes of its data (shape x itemsize)."""

    shape: tuple[int, ...]
    dtype: np.dtype
    fortran_order: bool
    data_bytes: int


def npy_header(
    stream: IO[bytes], available: int, what: str, max_rows: int | None = None
) -> NpyHeader:
    """Read an NPY header from ``stream`` and check shape x itemsize against ``available`` bytes.

    stream : positioned at the start of the NPY data (a file or a zip member).
    available : the bytes the NPY data may take (the file's size, or the member's uncompressed
        size); the header's own bytes count.
    what : how messages name the array, e.g. "'scan.npy'" or "'points'".
    max_rows : refuse more rows than this ("too_large"), before the size check.

    Only plain numeric dtypes pass ("bad_shape" otherwise); object arrays need pickles.
    """
    try:
        version = np.lib.format.read_magic(stream)
        reader = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0
        )
        shape, fortran_order, dtype = reader(stream)  # at most 10000 header bytes (numpy's cap)
    except (ValueError, SyntaxError, TypeError, EOFError) as error:
        reason = " ".join(str(error).split())[:120]
        raise InputError(
            f"{what} is not a readable NPY array ({reason})", ErrorCode.UNREADABLE
        ) from None
    if dtype.kind not in "biuf" or dtype.itemsize == 0:
        raise InputError(f"{what} must hold numbers, got dtype {dtype}", ErrorCode.BAD_SHAPE)
    if any(not isinstance(n, int) or n < 0 for n in shape):
        raise InputError(f"{what}: bad NPY shape {shape}", ErrorCode.UNREADABLE)
    if max_rows is not None and shape and shape[0] > max_rows:
        raise too_many_points(what, shape[0], max_rows)
    data_bytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if stream.tell() + data_bytes > available:
        raise InputError(
            f"{what} is truncated: its header declares shape {shape} of {dtype} "
            f"({data_bytes} bytes), {max(available - stream.tell(), 0)} bytes follow",
            ErrorCode.TRUNCATED,
        )
    return NpyHeader(tuple(shape), dtype, bool(fortran_order), data_bytes)


def check_zip_directory(path: Path) -> None:
    """Check a zip file's end record before ``zipfile`` reads its directory into memory.

    The directory must lie within the file and list at most ``MAX_NPZ_MEMBERS`` members (each
    becomes a ``ZipInfo`` object, far larger than its 46 bytes on disk).
    """
    name = path.name
    size = path.stat().st_size
    with open(path, "rb") as stream:
        tail_bytes = min(size, 22 + 65_535)
        stream.seek(size - tail_bytes)
        tail = stream.read(tail_bytes)
        at = tail.rfind(b"PK\x05\x06")
        if at < 0 or len(tail) - at < 22:
            raise InputError(
                f"{name!r} is not a zip (.npz) file: no end record", ErrorCode.UNREADABLE
            )
        entries, directory = _u(tail, at + 10, 2), _u(tail, at + 12, 4)
        if entries == 0xFFFF or directory == 0xFFFFFFFF:  # zip64: the real counts lie elsewhere
            locator = tail[at - 20 : at] if at >= 20 else b""
            if not locator.startswith(b"PK\x06\x07"):
                raise InputError(
                    f"{name!r}: a zip64 end record without its locator", ErrorCode.UNREADABLE
                )
            record_at = _u(locator, 8, 8)
            if record_at + 56 > size:
                raise InputError(
                    f"{name!r}: its zip64 end record lies past the end", ErrorCode.TRUNCATED
                )
            stream.seek(record_at)
            record = stream.read(56)
            if not record.startswith(b"PK\x06\x06"):
                raise InputError(f"{name!r}: a bad zip64 end record", ErrorCode.UNREADABLE)
            entries, directory = _u(record, 32, 8), _u(record, 40, 8)
    if entries > MAX_NPZ_MEMBERS:
        raise InputError(
            f"{name!r} lists {entries} arrays; an .npz of a cloud holds a few", ErrorCode.TOO_LARGE
        )
    if directory > size:
        raise InputError(
            f"{name!r}: its zip directory of {directory} bytes is truncated", ErrorCode.TRUNCATED
        )


def npz_member(
    archive: zipfile.ZipFile, member: str, what: str, max_rows: int | None = None
) -> NpyHeader:
    """Check one member of an open .npz and read its NPY header, decompressing a few bytes only.

    The member must be stored or deflated (what ``np.savez`` and ``np.savez_compressed`` write),
    its declared uncompressed size at most ``MAX_COMPRESSION_RATIO`` times its compressed size,
    and its NPY header's shape x itemsize within that uncompressed size.
    """
    info = archive.getinfo(member)
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise InputError(
            f"{what} is compressed with zip method {info.compress_type}; use np.savez or "
            "np.savez_compressed (stored or deflated)",
            ErrorCode.UNREADABLE,
        )
    if info.compress_type == zipfile.ZIP_STORED and info.file_size != info.compress_size:
        raise InputError(f"{what}: a stored member whose two sizes differ", ErrorCode.UNREADABLE)
    if info.file_size > max(info.compress_size, 1) * MAX_COMPRESSION_RATIO:
        raise InputError(
            f"{what} declares {info.file_size} bytes from {info.compress_size} compressed; "
            "deflate cannot do that",
            ErrorCode.UNREADABLE,
        )
    with archive.open(info) as stream:
        head = stream.read(8 + 4 + 10_000)  # magic, header length, numpy's largest header
    return npy_header(io.BytesIO(head), info.file_size, what, max_rows)


# ---------------------------------------------------------------------------------------- meshes


def off_counts(head: bytes, name: str, size: int) -> int:
    """The vertex count an OFF header declares, checked against the file's size."""
    words = b" ".join(
        line.split(b"#", 1)[0] for line in head.splitlines()[:64] if line.split(b"#", 1)[0].strip()
    ).split()
    if not words or not words[0].endswith(b"OFF"):
        raise InputError(f"{name!r} is not an OFF file", ErrorCode.UNREADABLE)
    counts = words[1:4] if words[0] == b"OFF" or len(words[0]) > 3 else []
    if len(counts) < 2 or not all(c.isdigit() for c in counts[:2]):
        raise InputError(
            f"{name!r}: the OFF header has no vertex and face counts", ErrorCode.UNREADABLE
        )
    vertices, faces = int(counts[0]), int(counts[1])
    if vertices * 6 + faces * 2 > size:  # "0 0 0\n" and "0\n" at the least
        raise InputError(
            f"{name!r} is truncated: its OFF header promises {vertices} vertices and {faces} faces",
            ErrorCode.TRUNCATED,
        )
    return vertices


def stl_triangles(head: bytes, name: str, size: int) -> int | None:
    """Triangles of a binary STL (its header count checked against the size); None for ascii."""
    if head.startswith(b"solid") and b"facet" in head[:1024]:
        return None
    if len(head) < 84:
        raise InputError(f"{name!r} is truncated inside its STL header", ErrorCode.TRUNCATED)
    triangles = struct.unpack_from("<I", head, 80)[0]
    if 84 + 50 * triangles != size:
        raise InputError(
            f"{name!r}: its binary STL header declares {triangles} triangles "
            f"({84 + 50 * triangles} bytes), the file has {size}",
            ErrorCode.TRUNCATED if 84 + 50 * triangles > size else ErrorCode.UNREADABLE,
        )
    return triangles
