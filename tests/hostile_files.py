"""Small valid files of the formats whose headers declare sizes, where those sizes sit, the
hostile files of issue 11 (the 227-byte LAS that claims 0xFFFFFFFF VLRs, NPZ bombs), and
Hypothesis strategies that mutate headers.

Everything is written here by plyfile, laspy and numpy; ``Field`` says where a header holds a
count (offset and width in bytes, little-endian), so a test can make it claim more than the file
holds.
"""

from __future__ import annotations

import io as stdio
import zipfile
from pathlib import Path
from typing import NamedTuple

import laspy
import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from laspy.vlrs.vlrlist import VLRList
from plyfile import PlyData, PlyElement

from tests.io_files import cube_points

N = 120
KINDS = ("ply", "ply_faces", "ply_ascii", "las", "las14", "laz", "npy", "npz", "npz_deflated")
SUFFIXES = {"ply_faces": ".ply", "ply_ascii": ".ply", "las14": ".las", "npz_deflated": ".npz"}
#: kinds where a count that claims more rows than the file holds is always detectable: a binary
#: PLY with a list element can give up list bytes to a longer vertex element and stay valid
OVER_CLAIM_KINDS = tuple(kind for kind in KINDS if kind != "ply_faces")


def cube(n: int = N, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) points on the surface of [-1, 1]^3 (on a 1/1000 grid) and their face normals."""
    points, normals = cube_points(n, seed)
    return np.round(points, 3), normals


def _las(path: Path, point_format: int, version: str, compress: bool, evlr: bool) -> Path:
    points, _ = cube()
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.zeros(3)
    header.vlrs.append(laspy.VLR("mslnet-test", 1, "a test record", b"0123456789"))
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.intensity = np.arange(N, dtype=np.uint16)
    if evlr:
        las.evlrs = VLRList([laspy.VLR("mslnet-test", 2, "an extended one", b"abcdef")])
    las.write(str(path), do_compress=compress)
    return path


def make(kind: str, folder: Path) -> Path:
    """One valid file of ``kind`` (one of ``KINDS``) holding ``N`` points, in ``folder``."""
    path = folder / f"{kind}{SUFFIXES.get(kind, '.' + kind)}"
    points, normals = cube()
    if kind.startswith("ply"):
        vertex = np.empty(N, dtype=[(name, "f4") for name in ("x", "y", "z", "nx", "ny", "nz")])
        for i, name in enumerate("xyz"):
            vertex[name], vertex["n" + name] = points[:, i], normals[:, i]
        face = np.empty(2, dtype=[("vertex_indices", "i4", (3,))])
        face["vertex_indices"] = [[0, 1, 2], [2, 3, 4]]
        elements = [PlyElement.describe(vertex, "vertex")]
        if kind != "ply":
            elements.append(PlyElement.describe(face, "face"))
        PlyData(elements, text=kind == "ply_ascii").write(str(path))
    elif kind == "las":
        _las(path, 3, "1.2", compress=False, evlr=False)
    elif kind == "las14":
        _las(path, 6, "1.4", compress=False, evlr=True)
    elif kind == "laz":
        _las(path, 6, "1.4", compress=True, evlr=False)
    elif kind == "npy":
        np.save(path, points)
    elif kind == "npz":
        np.savez(path, points=points, normals=normals)
    else:
        np.savez_compressed(path, points=points, normals=normals)
    return path


class Field(NamedTuple):
    """A count in a header: its bytes, and whether claiming more than the file holds must fail.

    ``refuse`` is False for fields a reader may ignore or recompute (a legacy count that LAS 1.4
    replaces, a zip member's compressed size), where a larger value can still read correctly.
    """

    name: str
    offset: int
    size: int
    refuse: bool


def value(data: bytes, field: Field) -> int:
    return int.from_bytes(data[field.offset : field.offset + field.size], "little")


def patch(data: bytes, field: Field, new: int) -> bytes:
    new %= 1 << (8 * field.size)
    return (
        data[: field.offset]
        + new.to_bytes(field.size, "little")
        + data[field.offset + field.size :]
    )


def fields(kind: str, data: bytes) -> list[Field]:
    """The count fields of a file of ``kind`` (binary formats; PLY counts are text)."""
    if kind in ("las", "las14", "laz"):
        header_size = int.from_bytes(data[94:96], "little")
        found = [
            Field("offset_to_point_data", 96, 4, True),
            Field("number_of_vlrs", 100, 4, True),
            Field("vlr_record_length", header_size + 20, 2, True),
        ]
        if kind == "las":
            found += [
                Field("legacy_point_count", 107, 4, True),
                Field("point_record_length", 105, 2, True),
            ]
        else:
            found += [Field("point_count", 247, 8, True)]
        if kind == "las14":
            found += [
                Field("number_of_evlrs", 243, 4, True),
                Field("start_of_first_evlr", 235, 8, True),
            ]
        return found
    if kind in ("npz", "npz_deflated"):
        end = data.rfind(b"PK\x05\x06")
        central = data.find(b"PK\x01\x02")
        return [
            Field("zip_entries", end + 10, 2, False),  # zipfile reads the directory by size
            Field("zip_directory_size", end + 12, 4, True),
            # a member may declare more than its array takes: the NPY header's shape (checked
            # against this size) decides what is read, and zip bombs are caught by the ratio
            Field("member_uncompressed_size", central + 24, 4, False),
        ]
    if kind == "npy":
        return [Field("npy_header_length", 8, 2, True)]
    return []


def npy_with_rows(data: bytes, rows: int) -> bytes | None:
    """An .npy's bytes with its header's first dimension replaced (None if it does not fit)."""
    length = int.from_bytes(data[8:10], "little")
    header = data[10 : 10 + length].decode("latin1")
    start = header.index("'shape': (") + len("'shape': (")
    end = header.index(",", start)
    text = (header[:start] + str(rows) + header[end:]).rstrip()
    if len(text) + 1 > length:
        return None
    return data[:10] + (text.ljust(length - 1) + "\n").encode("latin1") + data[10 + length :]


def ply_with_count(data: bytes, element: str, count: int) -> bytes:
    """A PLY's bytes with ``element``'s count replaced in its header."""
    end = data.index(b"end_header")
    head = data[:end].decode("ascii").splitlines()
    head = [
        f"element {element} {count}" if line.startswith(f"element {element} ") else line
        for line in head
    ]
    return ("\n".join(head) + "\n").encode("ascii") + data[end:]


def hostile_las_227() -> bytes:
    """Issue 11's file: a LAS 1.2 header alone (227 bytes, no points) claiming 0xFFFFFFFF VLRs."""
    header = laspy.LasHeader(point_format=0, version="1.2")
    buffer = stdio.BytesIO()
    laspy.LasData(header).write(buffer)
    data = bytearray(buffer.getvalue()[:227])
    data[100:104] = (0xFFFFFFFF).to_bytes(4, "little")
    return bytes(data)


def npz_bomb(path: Path, rows: int) -> Path:
    """An .npz whose ``points`` member is ``rows`` x 3 float64 zeros, deflated (~1030 : 1).

    Written in 8 MiB slices, so making it never holds the array.
    """
    header = {"descr": "<f8", "fortran_order": False, "shape": (rows, 3)}
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        with archive.open("points.npy", "w", force_zip64=True) as member:
            np.lib.format.write_array_header_1_0(member, header)
            zeros = bytes(8 << 20)
            left = rows * 3 * 8
            while left > 0:
                member.write(zeros[: min(left, len(zeros))])
                left -= len(zeros)
    return path


def npz_lzma(path: Path) -> Path:
    """A valid cloud in an .npz whose member is LZMA-compressed (numpy never writes that)."""
    points, _ = cube()
    buffer = stdio.BytesIO()
    np.save(buffer, points)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_LZMA) as archive:
        archive.writestr("points.npy", buffer.getvalue())
    return path


def npz_many_members(path: Path, members: int = 5000) -> Path:
    points, _ = cube()
    buffer = stdio.BytesIO()
    np.save(buffer, points)
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("points.npy", buffer.getvalue())
        for i in range(members):
            archive.writestr(f"junk{i}.npy", b"")
    return path


# -------------------------------------------------------------- Hypothesis strategies of mutants


@st.composite
def over_claims(draw, files_by_kind):
    """(kind, mutated bytes, what): one count of a header made larger than the file can hold."""
    kind = draw(st.sampled_from(OVER_CLAIM_KINDS))
    data = files_by_kind[kind].read_bytes()
    if kind in ("ply", "ply_ascii"):
        counts = [("vertex", N)] + ([("face", 2)] if kind == "ply_ascii" else [])
        element, actual = draw(st.sampled_from(counts))
        extra = draw(st.one_of(st.integers(1, 16), st.integers(17, 2**64)))
        return kind, ply_with_count(data, element, actual + extra), f"{element} +{extra}"
    if kind == "npy" and draw(st.booleans()):
        extra = draw(st.one_of(st.integers(1, 16), st.integers(17, 10**15)))
        mutated = npy_with_rows(data, N + extra)
        assume(mutated is not None)
        return kind, mutated, f"shape +{extra}"
    field = draw(st.sampled_from([f for f in fields(kind, data) if f.refuse]))
    actual = value(data, field)
    room = (1 << (8 * field.size)) - 1 - actual
    assume(room > 0)
    extra = draw(st.one_of(st.integers(1, min(16, room)), st.integers(1, room)))
    return kind, patch(data, field, actual + extra), f"{field.name} {actual} +{extra}"


@st.composite
def byte_mutants(draw, files_by_kind):
    """(kind, mutated bytes, what): one to four bytes of a header region set to anything."""
    kind = draw(st.sampled_from(KINDS))
    data = bytearray(files_by_kind[kind].read_bytes())
    if kind.startswith("ply"):
        region = data.index(b"end_header") + len(b"end_header\n")
    elif kind in ("las", "las14", "laz"):
        region = int.from_bytes(data[96:100], "little")  # header and VLRs
    elif kind == "npy":
        region = 10 + int.from_bytes(data[8:10], "little")
    else:
        region = len(data)  # an archive is all directory and member headers at this size
    for _ in range(draw(st.integers(1, 4))):
        at = draw(st.integers(0, region - 1))
        data[at] = draw(st.integers(0, 255))
    return kind, bytes(data), f"bytes of the first {region}"


def write_mutant(folder, kind: str, data: bytes):
    path = folder / f"mutant{SUFFIXES.get(kind, '.' + kind)}"
    path.write_bytes(data)
    return path


def check_mutants(strategy, folder: Path, check, *, examples: int) -> None:
    """Call ``check(kind, what, path)`` on ``examples`` mutants drawn from ``strategy`` (one of
    the above), each written to a file under ``folder``; hypothesis shrinks a failing one."""

    @settings(max_examples=examples, deadline=None, suppress_health_check=list(HealthCheck))
    @given(strategy)
    def run(mutant):
        kind, data, what = mutant
        check(kind, what, write_mutant(folder, kind, data))

    run()
