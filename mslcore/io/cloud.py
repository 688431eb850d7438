"""The cloud every reader answers, and the checks every reader shares.

``PointCloud`` is what ``read_cloud`` returns whatever the format; ``validate_points`` is the
check at the door that every cloud passes (the pipeline runs it on arrays it is handed too). The
limits on a cloud's size live here, and the helpers the format modules share: turning a parser's
exception into one line, refusing a declared count above ``MAX_POINTS``.

Names with a leading underscore are shared inside ``mslcore.io`` only, not part of its surface.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

from mslcore.bounds import bounding_extent
from mslcore.errors import ErrorCode, InputError, as_points, too_many_points

__all__ = ["MAX_POINTS", "MIN_POINTS", "PointCloud", "set_max_points", "validate_points"]

#: the smallest cloud the pipeline accepts.
MIN_POINTS = 16

#: the largest cloud a file may declare; beyond it a file is refused before it is read. Readers
#: look it up here when they run (``_max_points``), so ``set_max_points`` (or the tests'
#: lowering ``mslcore.io.cloud.MAX_POINTS``) reaches every format; ``mslcore.io.MAX_POINTS``
#: keeps this default.
MAX_POINTS = 100_000_000

#: the largest coordinate magnitude accepted: the features hold distances as float32 (to
#: 3.4e38), and beyond it they overflow into NaN or saturate into wrong answers
MAX_COORDINATE = 1e30
#: the smallest extent (largest side of the bounding box) accepted: below it a cloud's spacing
#: nears the pipeline's absolute floors (1e-12) and its answers are wrong
MIN_EXTENT = 1e-6

_NORMAL_NAMES = ("nx", "ny", "nz")


class PointCloud(NamedTuple):
    """A cloud as read from a file.

    points : (n, 3) coordinates, finite, in file order: float32 where the file stores them so
        (PLY ``float``, a float32 array), else float64.
    normals : (n, 3) float32 normals given by the file (not renormalised), or None.
    properties : the file's other per-point values, name -> (n,) array in its own dtype, in file
        order (PLY vertex properties, LAS dimensions, extra text columns); a mapping, which for
        LAS reads them from the file when first asked for (``mslcore.io.las.LasDimensions``).
    format : the input format, one of ``INPUT_FORMATS``.
    las : for LAS/LAZ input, its ``mslcore.io.las.LasSource`` (path and header), from which the
        writer streams its records again, keeping its point format, scale, offset and every
        dimension; None otherwise.
    """

    points: np.ndarray
    normals: np.ndarray | None
    properties: Mapping[str, np.ndarray]
    format: str
    las: object | None = None

    @property
    def n_points(self) -> int:
        return int(len(self.points))


def validate_points(points) -> np.ndarray:
    """Check a cloud's coordinates and return them as a contiguous (n, 3) array (float32 where
    they are float32, else float64: ``errors.as_points``).

    points : (n, 3) array_like of numbers.

    Raises ``InputError`` with code "bad_shape" (not (n, 3) numbers), "non_finite" (NaN or inf,
    or a coordinate beyond ``MAX_COORDINATE``), "too_few_points" (fewer than ``MIN_POINTS``) or
    "degenerate" (all points equal or collinear, or all within ``MIN_EXTENT``).
    """
    points = as_points(points, min_points=MIN_POINTS, keep_float32=True)
    largest = max(-float(points.min()), float(points.max()))  # no |points| copy of the cloud
    if largest > MAX_COORDINATE:
        raise InputError(
            f"a coordinate is {largest:.3g}, beyond +-{MAX_COORDINATE:.0e}; distances overflow "
            "there: rescale or shift the cloud",
            ErrorCode.NON_FINITE,
        )
    extent = bounding_extent(points)
    if not extent.any():
        raise InputError(
            "all points coincide (zero extent); a cloud needs a surface", ErrorCode.DEGENERATE
        )
    if extent.max() < MIN_EXTENT:
        raise InputError(
            f"the cloud spans only {extent.max():.3g}, under {MIN_EXTENT:.0e}; rescale its "
            "coordinates",
            ErrorCode.DEGENERATE,
        )
    variance = np.linalg.eigvalsh(_scatter_matrix(points, extent.max()))  # ascending
    if variance[1] <= 1e-12 * variance[2]:  # spread across the line below 1e-6 of its length
        raise InputError(
            "all points lie on one line; a cloud needs a surface", ErrorCode.DEGENERATE
        )
    return points


def _scatter_matrix(points: np.ndarray, scale: float, chunk: int = 1 << 20) -> np.ndarray:
    """The (3, 3) covariance of ``points`` / ``scale``, a million rows at a time: no centred
    copy of the whole cloud (24 bytes a point) just to test it for a line."""
    mean = points.mean(axis=0, dtype=np.float64)
    total = np.zeros((3, 3))
    for start in range(0, len(points), chunk):
        centred = (points[start : start + chunk] - mean) / scale
        total += centred.T @ centred
    return total / len(points)


def _validate_normals(normals, n: int) -> np.ndarray | None:
    if normals is None:
        return None
    normals = np.asarray(normals)
    if normals.dtype.kind not in "biuf" or normals.shape != (n, 3):
        raise InputError(
            f"normals must be an ({n}, 3) array of numbers, got shape {normals.shape}",
            ErrorCode.BAD_SHAPE,
        )
    with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become inf
        normals = np.ascontiguousarray(normals, dtype=np.float32)
    if not np.isfinite(normals).all():
        raise InputError(
            "some normals are NaN or infinite; fix them or leave the normals out",
            ErrorCode.NON_FINITE,
        )
    return normals


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    return text[:200]


def _max_points() -> int:
    """``MAX_POINTS`` as it stands now."""
    return MAX_POINTS


def set_max_points(limit: int) -> None:
    """Make ``limit`` the largest cloud every reader of this process accepts (``MAX_POINTS``):
    ``mslnet detect --max-points``, a service's ``MSLNET_MAX_POINTS`` above the default.

    Past one tile a cloud costs about 55 MiB of memory per million points: 2.9 GiB at 20M
    points, 7.1 GiB at 100M (BENCHMARKS.md, "A hundred million points").
    """
    global MAX_POINTS
    if int(limit) < MIN_POINTS:
        raise ValueError(f"the point limit must be >= {MIN_POINTS}, got {limit}")
    MAX_POINTS = int(limit)


def _check_count(count: int, what: str = "the file") -> None:
    limit = _max_points()
    if count > limit:
        raise too_many_points(what, count, limit)
