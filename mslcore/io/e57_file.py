"""An E57 file's container checked before libE57 opens it: the 48-byte header against the
file's size, and the XML section against what libE57 can parse in bounded time and memory.

libE57 trusts the header's lengths and builds the whole XML tree, in time that grows with the
square of a node's children and the cube of the tree's depth; so a cut file would be a libE57
traceback and a hostile tree minutes of work. ``check_file`` refuses both first, with the one-line
``InputError`` of every format: "truncated", "unreadable" or "too_large".
"""

from __future__ import annotations

import math
import struct
import xml.parsers.expat
from collections.abc import Iterator
from pathlib import Path

from mslcore.errors import ErrorCode, InputError

__all__ = ["MAX_XML_BYTES", "MAX_XML_DEPTH", "MAX_XML_WORK", "SIGNATURE", "check_file"]

#: the first bytes of every E57 file.
SIGNATURE = b"ASTM-E57"
#: signature, version major/minor, filePhysicalLength, xmlPhysicalOffset, xmlLogicalLength,
#: pageSize (ASTM E2807 section 8.2).
_HEADER = struct.Struct("<8sIIQQQQ")
_PAGE = 1024  # bytes of a page: 1020 of data, then a CRC-32C
#: the largest XML section opened: libE57's tree takes about five times its size in memory
#: (16 MiB: 80 MB and 2 s), and a scan or an image needs 1-4 KB of it; 8 MiB keeps the API's
#: inspection of an upload near 40 MB.
MAX_XML_BYTES = 8 << 20
#: the deepest XML tree opened: an E57 tree is about ten levels deep, and libE57's parse time
#: grows with the cube of the depth (40,000 levels: 6 s).
MAX_XML_DEPTH = 64
#: the most sibling comparisons libE57 may make building the tree: it checks each new child of a
#: Structure (its name) or of a homogeneous Vector (its type) against every earlier one, so a
#: node of n children costs n^2 / 2 (25,000 children: 10-14 s). 2e7 is about a second, and lets
#: a homogeneous ``data3D`` hold 6,000 scans (libE57 writes heterogeneous ones: not counted).
MAX_XML_WORK = 20_000_000


def check_file(path: Path) -> None:
    """The file header against the file's size, then the XML section (``_check_xml``)."""
    name, size = repr(path.name), path.stat().st_size
    with open(path, "rb") as stream:
        head = stream.read(_HEADER.size)
    if not head.startswith(SIGNATURE[: len(head)]):
        raise InputError(f"{name} is not an E57 file (no ASTM-E57 signature)", ErrorCode.UNREADABLE)
    if len(head) < _HEADER.size:
        raise InputError(
            f"{name} is truncated: {size} bytes, no full E57 header", ErrorCode.TRUNCATED
        )
    _, major, minor, length, xml_offset, xml_length, page = _HEADER.unpack(head)
    if major != 1:
        raise InputError(
            f"{name}: unsupported E57 version {major}.{minor} (or a corrupt header)",
            ErrorCode.UNREADABLE,
        )
    if length != size:
        raise InputError(
            f"{name} is {'truncated' if size < length else 'corrupt'}: {size} bytes, its E57 "
            f"header declares {length}",
            ErrorCode.TRUNCATED if size < length else ErrorCode.UNREADABLE,
        )
    if page != _PAGE or length % _PAGE:
        raise InputError(f"{name} is corrupt: E57 pages of {page} bytes", ErrorCode.UNREADABLE)
    if xml_length > MAX_XML_BYTES:
        raise InputError(
            f"{name} has an XML section of {xml_length} bytes; at most {MAX_XML_BYTES} are read",
            ErrorCode.TOO_LARGE,
        )
    if xml_offset + xml_length > size:  # a logical length: the CRCs make it longer still
        raise InputError(
            f"{name} is truncated: its XML section ends past the file", ErrorCode.TRUNCATED
        )
    _check_xml(path, xml_offset, xml_length)


def _check_xml(path: Path, offset: int, length: int) -> None:
    """Parse the XML section with expat (streaming, entity expansion bounded) and refuse, before
    libE57 builds it, a tree deeper than ``MAX_XML_DEPTH`` or costing over ``MAX_XML_WORK``
    sibling comparisons: libE57 takes minutes over such trees, where real files take
    milliseconds. A number of a scan's pose (a Float under ``pose``) that is not a finite
    number (``NaN``, ``abc``) is refused too: libE57 reads such text as 0, so the scan would be
    placed silently where its file does not put it."""
    name = repr(path.name)
    # per open element: [whether libE57 compares its children pairwise, its children so far]
    stack: list[list] = []
    work = 0
    poses = 0  # the open ``pose`` elements
    number: list[str] | None = None  # the text of the pose's Float being read

    def start(element, attributes) -> None:
        nonlocal work, poses, number
        poses += element == "pose"
        number = [] if poses and attributes.get("type") == "Float" else None
        if stack and stack[-1][0]:
            stack[-1][1] += 1
            work += stack[-1][1]
            if work > MAX_XML_WORK:
                raise InputError(
                    f"{name} is corrupt: its XML tree has too many siblings for libE57 "
                    f"(over {MAX_XML_WORK} comparisons)",
                    ErrorCode.UNREADABLE,
                )
        kind = attributes.get("type")
        pairwise = kind == "Structure" or (
            kind == "Vector" and attributes.get("allowHeterogeneousChildren") != "1"
        )
        stack.append([pairwise, 0])
        if len(stack) > MAX_XML_DEPTH:
            raise InputError(
                f"{name} is corrupt: its XML tree is over {MAX_XML_DEPTH} levels deep",
                ErrorCode.UNREADABLE,
            )

    def text(data: str) -> None:
        if number is not None:
            number.append(data)

    def end(element) -> None:
        nonlocal poses, number
        stack.pop()
        if number is not None and (value := "".join(number).strip()):
            try:
                finite = math.isfinite(float(value))
            except ValueError:
                finite = False
            if not finite:
                raise InputError(
                    f"{name} is corrupt: a scan's pose holds {value[:40]!r} as its {element}, "
                    "not a finite number",
                    ErrorCode.UNREADABLE,
                )
        number = None
        poses -= element == "pose"

    parser = xml.parsers.expat.ParserCreate()
    parser.StartElementHandler, parser.EndElementHandler = start, end
    parser.CharacterDataHandler = text
    try:
        for block in _xml_blocks(path, offset, length):
            parser.Parse(block, False)
        parser.Parse(b"", True)
    except xml.parsers.expat.ExpatError as error:
        raise InputError(
            f"{name} is corrupt: its XML section is not well formed ({error})", ErrorCode.UNREADABLE
        ) from None


def _xml_blocks(path: Path, offset: int, length: int, pages: int = 1024) -> Iterator[bytes]:
    """The XML section's bytes, ``pages`` pages at a time, less each page's CRC."""
    page, skip = divmod(offset, _PAGE)
    with open(path, "rb") as stream:
        while length > 0:
            stream.seek(page * _PAGE)
            block = stream.read(pages * _PAGE)
            if not block:
                raise InputError(
                    f"{path.name!r} is truncated: its XML section ends past the file",
                    ErrorCode.TRUNCATED,
                )
            data = b"".join(block[i : i + _PAGE - 4] for i in range(0, len(block), _PAGE))
            data = data[skip : skip + length]
            yield data
            length -= len(data)
            page, skip = page + pages, 0
