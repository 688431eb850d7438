"""Which format a file is in: by its extension, else by its first bytes; and which format a
result is written in, by its extension.

Sniffing reads at most the first 4 KiB (``_head``), so the API can tell an upload's format
without reading it; binary STL has no magic and needs its extension.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

from mslcore.config import OUTPUT_FORMATS
from mslcore.errors import ErrorCode, InputError
from mslcore.io import e57
from mslcore.io.cloud import _one_line
from mslcore.io.text import _numbers, plain_text

__all__ = [
    "EXTENSIONS",
    "INPUT_FORMATS",
    "LAS_FORMATS",
    "InputFormat",
    "detect_format",
    "output_format_for",
]


class InputFormat(StrEnum):
    """The formats ``read_cloud`` reads."""

    PLY = "ply"
    XYZ = "xyz"  # whitespace or comma separated text: .xyz, .txt, .csv, .pts
    NPY = "npy"
    NPZ = "npz"
    MESH = "mesh"  # OBJ, OFF or STL, sampled or read as vertices
    LAS = "las"
    LAZ = "laz"
    E57 = "e57"


#: the registry's values as plain strings
INPUT_FORMATS = tuple(f.value for f in InputFormat)
#: the LAS formats: read through laspy, and written only for a LAS input (its records kept)
LAS_FORMATS = (InputFormat.LAS.value, InputFormat.LAZ.value)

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
            f"cannot tell the format of {path.name!r} from its extension or its first bytes: "
            f"name it with one of {', '.join(sorted(EXTENSIONS))}",
            ErrorCode.UNKNOWN_FORMAT,
        )
    return sniffed


def resolve_format(path: Path, format: str | None, head: bytes) -> tuple[str, str | None]:
    """The input format of ``path`` and, for a mesh, its type ("obj", "off", "stl").

    ``format`` as the caller gave it (an alias such as "txt", or a mesh type, allowed), or None
    to detect it; ``head`` is the file's first bytes (``_head``). The mesh type is the one given,
    else the extension's, else the content's, or None when none tells. Raises ``InputError``
    "unknown_format" for a format that is not one of ``INPUT_FORMATS``.
    """
    mesh_type = None
    if format is None:
        format = detect_format(path)
    else:
        format = _FORMAT_ALIASES.get(format.lower(), format.lower())
        if format in _MESH_TYPES:
            format, mesh_type = "mesh", format
        if format not in INPUT_FORMATS:
            raise InputError(
                f"unknown input format {format!r}; use one of {INPUT_FORMATS}",
                ErrorCode.UNKNOWN_FORMAT,
            )
    if format == "mesh" and mesh_type is None:
        suffix = path.suffix.lower().lstrip(".")
        mesh_type = suffix if suffix in _MESH_TYPES else _mesh_type(head)
    return format, mesh_type


def _head(path: Path, size: int = 4096) -> bytes:
    if path.is_dir():
        raise InputError(
            f"{path.name or str(path)!r} is a folder, not a cloud file", ErrorCode.UNREADABLE
        )
    if path.exists() and not path.is_file():
        raise InputError(
            f"{path.name!r} is not a regular file (a device, FIFO or socket)", ErrorCode.UNREADABLE
        )
    if not path.is_file():
        raise InputError(f"no such file: {path.name!r}", ErrorCode.NOT_FOUND)
    try:
        with open(path, "rb") as stream:
            head = stream.read(size)
    except OSError as error:
        raise InputError(
            f"cannot open {path.name!r}: {_one_line(error)}", ErrorCode.UNREADABLE
        ) from None
    if not head:
        raise InputError(f"{path.name!r} is empty", ErrorCode.EMPTY)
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
        text = plain_text(head).decode("ascii")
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
                ErrorCode.UNSUPPORTED_OUTPUT,
            )
        return default
    if suffix not in _OUTPUT_EXTENSIONS:
        raise InputError(
            f"cannot write {suffix!r} files; use one of {', '.join(_OUTPUT_EXTENSIONS)}",
            ErrorCode.UNSUPPORTED_OUTPUT,
        )
    return _OUTPUT_EXTENSIONS[suffix]
