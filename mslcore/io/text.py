"""XYZ-like text in: rows of 3 or more numbers (.xyz .txt .csv .pts .asc), after at most a few
header lines.

Numbers may be separated by blanks, commas or semicolons (or written with decimal commas, then
separated by semicolons, tabs or blanks: ``_decimal_commas``), each in double quotes or not
(``_unquoted``), and ``#`` or ``//`` comments may follow the header; a header line names the
columns (``_header_names``), and a Leica PTS of several scans has each scan's point count on a
line of its own (``_without_scan_counts``). The body is parsed
in one ``np.fromstring`` call and its rows counted with numpy (``_row_lengths``), not line by
line in Python.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from mslcore.errors import ErrorCode, InputError
from mslcore.io.cloud import _NORMAL_NAMES, PointCloud

#: the UTF-8 byte-order mark spreadsheet exports put before the first row: it is no header,
#: and a row read as one would be a point lost without a word
_BOM = b"\xef\xbb\xbf"
_UTF16_BOMS = (b"\xff\xfe", b"\xfe\xff")  # Windows "Unicode" text exports

#: the most numbers a row may hold: a point table has a few columns (PTS 7, exports a few
#: dozen); a file of one endless line of numbers is none, and parsing it whole costs about
#: 8 bytes of memory per byte of the file before its rows are found unequal
MAX_COLUMNS = 1024

_FILLED = np.ones(256, dtype=bool)  # byte -> not whitespace
_FILLED[[ord(c) for c in " \t\r\n\v\f"]] = False


#: one field of a row written with decimal commas (``-0,8287``, ``12``, ``1,5e3``)
_COMMA_NUMBER = re.compile(rb"[+-]?(?:\d+(?:,\d+)?|,\d+)(?:[eE][+-]?\d+)?")


def _decimal_commas(row: bytes) -> bool:
    """Whether a row of numbers is written with decimal commas, as a European locale exports
    a table (``-0,8287;0,5000;0,1506``, tabs or blanks between): its fields, split at
    semicolons, tabs and blanks, are three or more, each a number with at most one comma,
    some with one. Such commas were read as separators: every number split in two (x -0,
    y 8287, z 0, three more columns), and the wrong cloud labeled without a word. A
    comma-separated row (``1.5,2.5,3.5``, ``1, 2, 3``) is none: it splits into fewer fields,
    or fields that end in their comma."""
    fields = re.split(rb"[;\s]+", row.strip())
    return (
        len(fields) >= 3
        and all(_COMMA_NUMBER.fullmatch(field) for field in fields)
        and any(b"," in field for field in fields)
    )


#: the most lines before a text cloud's first row that are neither blank nor comments
_HEADER_LINES = 8
_BLANK_OR_COMMENT = re.compile(rb"\s*(?:$|#|//)")


def _numbers(line: str, decimal_commas: bool = False) -> list[float] | None:
    line = line.replace(",", ".") if decimal_commas else line.replace(",", " ")
    tokens = line.replace(";", " ").split()
    try:
        return [float(token) for token in tokens]
    except ValueError:
        return None


def _header_names(line: str) -> list[str]:
    """A header line's column names: split at its commas, semicolons or tabs where it has any,
    else at blanks. A name may hold blanks where a separator stands between the names: a
    spreadsheet's "Point X,Point Y,..." or CloudCompare's ``//X,Y,Z,C2C absolute distances``,
    whose names were split at the blanks, no longer matched the columns and were all lost
    (``field_3``)."""
    text = line.lstrip("#/ ").rstrip()
    if not re.search(r"[,;\t]", text):
        return text.split()
    names = [name.strip() for name in re.split(r"[,;\t]", text)]
    return names[:-1] if names[-1] == "" else names  # a separator after the last name


def plain_text(data: bytes) -> bytes:
    """Text bytes as the parser reads them: without a UTF-8 byte-order mark, UTF-16 (with its
    mark) re-encoded as ASCII, and classic Mac line ends (CR alone) made newlines."""
    if data.startswith(_UTF16_BOMS):
        data = data.decode("utf-16", "replace").encode("ascii", "replace")
    data = data.removeprefix(_BOM)
    if b"\n" not in data and b"\r" in data:  # a newline is found at once in most files
        data = data.replace(b"\r", b"\n")
    return data


def _unquoted(data: bytes) -> bytes:
    """A table as spreadsheets export it, each field in double quotes (``"1.5","2.5","3.5"``,
    or ``"1,5";"2,5";"3,5"``), without its quotes: they are made blanks, and a comma inside
    quotes, where no separator can stand, a decimal point. Such a table was refused, "no row
    of at least 3 numbers". One pass of numpy over the bytes (a quote's parity tells inside
    from outside), as the body's parse is; a stray quote leaves commas read as points after
    it, which the parse then refuses (``1.5.2.5``), never a wrong number."""
    text = np.frombuffer(data, dtype=np.uint8).copy()
    quotes = text == ord('"')
    inside = np.logical_xor.accumulate(quotes)
    inside &= text == ord(",")
    text[inside] = ord(".")
    text[quotes] = ord(" ")
    return text.tobytes()


def _read_xyz(path: Path, data: bytes | None = None) -> PointCloud:
    """Parse a text table: the whole file, or ``data`` (the API inspects a sample that way)."""
    sample = data is not None
    data = plain_text(path.read_bytes() if data is None else data)
    if b'"' in data:
        data = _unquoted(data)
    lines = data[: 1 << 16].splitlines()
    header_lines, names, counted = 0, None, 0
    for line in lines:
        numbers = _numbers(line.decode("ascii", "replace"))
        if numbers is not None and len(numbers) >= 3:
            break
        header_lines += 1
        if line.strip():
            names = _header_names(line.decode("ascii", "replace"))
        # blank lines and comments are no header lines: a scanner's export may open with a
        # block of 20 comment lines, which was refused as holding no row of numbers
        counted += not _BLANK_OR_COMMENT.match(line)
        if counted == _HEADER_LINES:
            break
    else:
        counted = _HEADER_LINES
    if counted == _HEADER_LINES:
        raise InputError(
            f"{path.name!r}: no row of at least 3 numbers in its first lines", ErrorCode.UNREADABLE
        )
    decimal_commas = _decimal_commas(line)
    if decimal_commas:
        numbers = _numbers(line.decode("ascii", "replace"), decimal_commas=True)
    columns = len(numbers)
    if columns > MAX_COLUMNS:
        raise InputError(
            f"{path.name!r}: its first row holds {columns} numbers or more; a point table has "
            f"at most {MAX_COLUMNS} columns (x y z first), one row a line",
            ErrorCode.BAD_SHAPE,
        )
    body_start = 0
    for _ in range(header_lines):
        body_start = data.index(b"\n", body_start) + 1
    body = data[body_start:].replace(b",", b"." if decimal_commas else b" ").replace(b";", b" ")
    if b"#" in body or b"//" in body:  # comment lines (or trailing comments) after the header
        body = re.sub(rb"(#|//)[^\n]*", b"", body)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            values = np.fromstring(body, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            raise InputError(
                f"{path.name!r}: a value is not a number (only numbers may follow the header)",
                ErrorCode.UNREADABLE,
            ) from None
    lengths = _row_lengths(body)
    if values.size == lengths.sum() and not (lengths == columns).all():
        values, lengths = _without_scan_counts(values, lengths, columns, partial=sample)
    if values.size != lengths.sum() or not (lengths == columns).all():
        bad = int(np.count_nonzero(lengths != columns))
        raise InputError(
            f"{path.name!r}: {bad} rows do not hold {columns} numbers like the first",
            ErrorCode.BAD_SHAPE,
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


def _without_scan_counts(
    values: np.ndarray, lengths: np.ndarray, columns: int, *, partial: bool
) -> tuple[np.ndarray, np.ndarray]:
    """The numbers and row lengths of a table less its scans' count lines, where it has some.

    A Leica PTS file of several scans (Cyclone's export) gives each scan's rows after a line
    holding its point count; the first such line is the header, the others stood between the
    rows and the file was refused ("1 rows do not hold 7 numbers"). A line of one number is
    taken for a count only where every other row holds ``columns`` numbers and each such number
    counts the rows up to the next one (the last, in a ``partial`` sample, at least the rows
    left); otherwise the table is given back as it is, for the caller to refuse.
    """
    single = np.flatnonzero(lengths == 1)
    if not len(single) or not (lengths[lengths != 1] == columns).all():
        return values, lengths
    at = np.concatenate([[0], np.cumsum(lengths)[:-1]])[single]  # each count's place in values
    counts = values[at]
    rows = np.diff(np.concatenate([single, [len(lengths)]])) - 1
    fits = counts == rows
    if partial:
        fits[-1] = rows[-1] <= counts[-1]
    if not fits.all():
        return values, lengths
    return np.delete(values, at), np.delete(lengths, single)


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
