"""NumPy files in and out: NPY and NPZ clouds read, NPZ results written.

An NPY holds an (n, 3) or (n, 6) array (points, then normals); an NPZ arrays ``points`` and
optionally ``normals``. Headers and zip directories are checked against the file's size
(``mslcore.io.headers``) before an array is allocated, and pickles are never loaded.
"""

from __future__ import annotations

import contextlib
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

import numpy as np

from mslcore.errors import ErrorCode, InputError
from mslcore.io import headers
from mslcore.io.cloud import PointCloud, _check_count, _max_points
from mslcore.result import Detection


def _table_cloud(array: np.ndarray, fmt: str, what: str) -> PointCloud:
    if array.ndim != 2 or array.shape[1] not in (3, 6):
        raise InputError(
            f"{what} must be an (n, 3) or (n, 6) array, got shape {array.shape}",
            ErrorCode.BAD_SHAPE,
        )
    normals = array[:, 3:6] if array.shape[1] == 6 else None
    return PointCloud(array[:, :3], normals, {}, fmt)


def _check_npy(header: headers.NpyHeader, what: str) -> None:
    shape = header.shape
    if len(shape) != 2 or shape[1] not in (3, 6):
        raise InputError(
            f"{what} must be an (n, 3) or (n, 6) array of numbers, got {shape} of {header.dtype}",
            ErrorCode.BAD_SHAPE,
        )
    _check_count(shape[0], what)


def _read_npy(path: Path) -> PointCloud:
    what = repr(path.name)
    with open(path, "rb") as stream:
        _check_npy(headers.npy_header(stream, path.stat().st_size, what, _max_points()), what)
        stream.seek(0)
        array = np.lib.format.read_array(stream, allow_pickle=False)
    return _table_cloud(array, "npy", what)


@contextlib.contextmanager
def _open_npz(path: Path) -> Iterator[tuple[zipfile.ZipFile, dict[str, headers.NpyHeader]]]:
    """``path``'s archive and the NPY headers of its ``points`` (which it must have) and
    ``normals`` (if it has them), each checked (``_check_npy``) before any array is read; the
    zip directory is checked before zipfile reads it into memory."""
    headers.check_zip_directory(path)
    with zipfile.ZipFile(path) as archive:
        members = set(archive.namelist())
        if "points.npy" not in members:
            raise InputError(
                f"{path.name!r} has no 'points' array (found {sorted(members)[:5]})",
                ErrorCode.BAD_SHAPE,
            )
        found = {}
        for name in ("points", "normals"):
            if f"{name}.npy" in members:
                what = repr(name)
                found[name] = headers.npz_member(archive, f"{name}.npy", what, _max_points())
                _check_npy(found[name], what)
        yield archive, found


def _read_npz(path: Path) -> PointCloud:
    with _open_npz(path) as (archive, found):
        arrays = {}
        for name in found:
            with archive.open(f"{name}.npy") as stream:
                arrays[name] = np.lib.format.read_array(stream, allow_pickle=False)
    points, normals = arrays["points"], arrays.get("normals")
    if points.shape[1] != 3:
        raise InputError(
            f"'points' must be an (n, 3) array, got shape {points.shape}", ErrorCode.BAD_SHAPE
        )
    return PointCloud(points, normals, {}, "npz")


_WRITE_ROWS = 1 << 20  # rows converted and written at a time


def write_npy(
    stream: IO[bytes],
    shape: tuple[int, ...],
    dtype,
    block: Callable[[int, int], np.ndarray],
) -> None:
    """Write an ``.npy`` array of ``shape`` (n, ...) and ``dtype`` to ``stream``, its rows
    ``block(start, stop)`` ``_WRITE_ROWS`` at a time: a large array is never held whole in
    this type (a float64 copy of a float32 cloud's coordinates is 24 bytes a point)."""
    dtype = np.dtype(dtype)
    header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False}
    np.lib.format.write_array_header_1_0(stream, {**header, "shape": tuple(shape)})
    for start in range(0, shape[0], _WRITE_ROWS):
        stop = min(shape[0], start + _WRITE_ROWS)
        rows = np.ascontiguousarray(block(start, stop), dtype=dtype)
        if rows.shape != (stop - start, *shape[1:]):
            raise ValueError(f"rows {start}:{stop} have shape {rows.shape}, not {shape[1:]}")
        stream.write(memoryview(rows.reshape(-1).view(np.uint8)))


def _write_npz(stream: IO[bytes], cloud: PointCloud, detection: Detection) -> None:
    """The NPZ ``np.savez`` would write (stored, not compressed), array by array in blocks."""
    n = cloud.n_points
    members = [
        ("points", (n, 3), np.float64, lambda a, b: cloud.coordinates(slice(a, b))),
        ("normals", (n, 3), np.float32, lambda a, b: detection.normals[a:b]),
        ("sharp", (n,), np.uint8, lambda a, b: detection.labels[a:b]),
        ("sharpness", (n,), np.float32, lambda a, b: detection.sharpness[a:b]),
        ("outlier", (n,), np.uint8, lambda a, b: detection.outlier_flags(slice(a, b))),
    ]
    with zipfile.ZipFile(stream, mode="w", compression=zipfile.ZIP_STORED) as archive:
        for name, shape, dtype, block in members:
            with archive.open(f"{name}.npy", mode="w", force_zip64=True) as member:
                write_npy(member, shape, dtype, block)
