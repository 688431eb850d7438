"""``write_detection``: a detection written for every point of its cloud, as PLY, JSON, NPZ or
LAS/LAZ (``ply``, ``arrays``, ``las`` write the bytes), atomically.

Every format is written to a temporary file in the target's directory, then moved over the
target (``write_atomically``), so a reader never sees half a file and a failed write keeps the
old one. ``detection_summary`` builds the JSON document.
"""

from __future__ import annotations

import errno
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

import numpy as np

import mslcore
from mslcore.config import OUTPUT_FORMATS
from mslcore.errors import ErrorCode, InputError
from mslcore.io.arrays import _write_npz
from mslcore.io.cloud import PointCloud
from mslcore.io.formats import LAS_FORMATS, output_format_for
from mslcore.io.las import write_labeled_las
from mslcore.io.ply import VIEWERS, _write_ply
from mslcore.result import Detection

__all__ = ["detection_summary", "write_atomically", "write_detection"]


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
    float32 and ``outlier`` uchar 0/1. JSON: n_points, n_sharp, n_outliers, n_copies,
    threshold, band, min_feature_points, network_points (every point at full resolution, fewer
    for a preview), tiles, roughness and noise_factor (a cloud seen coarser for its noise,
    ``mslcore.noise``: its roughness, and how many times coarser; null and 1 for one seen as it
    lies), sharp_indices, outlier_indices, sharpness, timings, model, mslnet_version. NPZ:
    points, normals, sharp (uint8), sharpness (float32), outlier (uint8). LAS/LAZ (LAS input
    only): the input's records, point format, scale and offset, extra-bytes dimensions
    ``sharpness`` (float32) and ``outlier`` (uint8), sharp points classified ``sharp_class``
    and outliers ``LAS_NOISE_CLASS`` (7, noise).

    Raises ``InputError`` "unsupported_output" for an unknown format, or LAS output without LAS
    input; ``ValueError`` when ``detection`` does not match ``cloud``.
    """
    fmt = output_format_for(path) if format is None else format.lower()
    if fmt not in OUTPUT_FORMATS:
        raise InputError(
            f"cannot write {fmt!r}; use one of {OUTPUT_FORMATS}", ErrorCode.UNSUPPORTED_OUTPUT
        )
    if viewer is not None and viewer not in VIEWERS:
        raise InputError(
            f"viewer must be one of {VIEWERS} or None, got {viewer!r}", ErrorCode.BAD_OPTION
        )
    if fmt in LAS_FORMATS and cloud.las is None:
        raise InputError(
            f"{fmt.upper()} output needs LAS/LAZ input (this one was {cloud.format}); write ply, json or npz",
            ErrorCode.UNSUPPORTED_OUTPUT,
        )
    if detection.n_points != cloud.n_points:
        raise ValueError(
            f"the detection has {detection.n_points} points but the cloud {cloud.n_points}"
        )
    if fmt == "ply":
        write_atomically(path, lambda stream: _write_ply(stream, cloud, detection, ascii, viewer))
    elif fmt == "json":
        write_atomically(
            path,
            lambda stream: _write_json(stream, detection, include_sharpness, cloud.left_out),
        )
    elif fmt == "npz":
        write_atomically(path, lambda stream: _write_npz(stream, cloud, detection))
    else:
        write_atomically(
            path,
            lambda stream: write_labeled_las(
                stream, cloud.las, detection, sharp_class, compress=fmt == "laz"
            ),
        )


def detection_summary(detection: Detection, *, include_sharpness: bool = True) -> dict:
    """The JSON document of a detection, as a dict of plain Python values."""
    summary = _summary(detection, include_sharpness)
    for name, values in _per_point_lists(detection).items():
        if name in summary:
            summary[name] = _json_items(name, values)
    return summary


_JSON_CHUNK = 1 << 20  # per-point values turned into Python objects at once when writing
_SEPARATORS = (",", ":")


def _per_point_lists(detection: Detection) -> dict[str, np.ndarray]:
    """The summary's per-point lists, as arrays."""
    outliers = detection.outliers
    return {
        "sharp_indices": np.flatnonzero(detection.labels),
        "outlier_indices": np.zeros(0, np.int64) if outliers is None else np.flatnonzero(outliers),
        "sharpness": np.asarray(detection.sharpness),
    }


def _json_items(name: str, values: np.ndarray) -> list:
    """Per-point values as the document holds them (sharpness to 4 decimals)."""
    if name == "sharpness":
        return np.round(values.astype(np.float64), 4).tolist()
    return values.tolist()


def _write_json(
    stream: IO[bytes], detection: Detection, include_sharpness: bool, left_out=()
) -> None:
    """``detection_summary`` as ``json.dumps`` writes it, its per-point lists ``_JSON_CHUNK``
    values at a time: a cloud of any size costs one chunk's Python objects, not every point's.
    ``left_out``: the input's values no output carries (``PointCloud.left_out``), listed as
    ``left_out`` where there are any."""
    summary = _summary(detection, include_sharpness)
    if left_out:
        summary["left_out"] = list(left_out)
    text = json.dumps(summary, allow_nan=False, separators=_SEPARATORS)
    for name, values in _per_point_lists(detection).items():
        if name not in summary:
            continue
        head, text = text.split(json.dumps(_placeholder(name)), 1)
        stream.write(head.encode() + b"[")
        for start in range(0, len(values), _JSON_CHUNK):
            chunk = values[start : start + _JSON_CHUNK]  # its list freed once it is text
            items = json.dumps(_json_items(name, chunk), allow_nan=False, separators=_SEPARATORS)
            stream.write(("," if start else "").encode() + items[1:-1].encode())
        stream.write(b"]")
    stream.write(text.encode())


def _placeholder(name: str) -> str:
    return f"\x00{name}\x00"  # no summary value holds a NUL


def _summary(detection: Detection, include_sharpness: bool) -> dict:
    """The document with a placeholder string for each per-point list."""
    summary = {
        "n_points": detection.n_points,
        "n_sharp": detection.n_sharp,
        "n_outliers": detection.n_outliers,
        "n_copies": detection.n_copies,
        "threshold": float(detection.threshold),
        "band": detection.band,
        "min_feature_points": detection.min_feature_points,
        "network_points": detection.network_points,
        "tiles": detection.tiles,
        "roughness": None if detection.noise is None else round(detection.noise.roughness, 4),
        "noise_factor": 1 if detection.noise is None else detection.noise.factor,
        "sharp_indices": _placeholder("sharp_indices"),
        "outlier_indices": _placeholder("outlier_indices"),
    }
    if include_sharpness:
        summary["sharpness"] = _placeholder("sharpness")
    summary["timings"] = {
        str(stage): float(seconds) for stage, seconds in detection.timings.items()
    }
    summary["model"] = {str(key): str(value) for key, value in detection.model.items()}
    summary["mslnet_version"] = mslcore.__version__
    return summary


def write_atomically(path, write: Callable[[IO[bytes]], object]) -> None:
    """Write a file whole or not at all.

    path : str or os.PathLike of the file; its directory must exist.
    write : called once with a temporary file in that directory, open for binary writing.

    The temporary file is flushed, synced, given mode 0644 and moved over ``path``
    (``os.replace``). On any exception, ``KeyboardInterrupt`` included, it is deleted, ``path``
    is left as it was and the exception propagates.

    A symbolic link is written through (its target replaced, the link kept); an existing path
    that is not a regular file (a device such as ``/dev/null``, a FIFO, a socket) is refused
    with ``OSError``, since replacing it would delete the node (as root, ``/dev/null`` itself).
    """
    path = Path(path)
    if path.is_symlink():
        path = path.resolve()
    if path.exists() and not (path.is_file() or path.is_dir()):  # a folder: os.replace says so
        raise OSError(errno.EINVAL, "not a regular file (a device or FIFO is not replaced)", path)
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
