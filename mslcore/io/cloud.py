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

__all__ = [
    "MAX_POINTS",
    "MIN_POINTS",
    "LocalFrame",
    "PointCloud",
    "set_max_points",
    "validate_points",
]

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


class LocalFrame(NamedTuple):
    """How a cloud held as float32 offsets on its file's integer grid (LAS/LAZ) maps back to the
    file's coordinates, exactly.

    A file's coordinate is ``grid * scale + offset`` with integer ``grid`` (LAS's X, Y, Z); the
    cloud holds ``(grid - mid) * scale`` as float32, 12 bytes a point rather than 24. The reader
    keeps this frame only where every ``|grid - mid|`` is at most ``MAX_STEPS``, where float32
    holds each offset to within a quarter of a step, so ``round(offset / scale) + mid`` is the
    file's ``grid`` again: writers give the file's own coordinates, and detection sees them to
    within a quarter of the file's resolution, centred (so no precision is spent on a
    georeferenced origin).

    scale, offset : (3,) float64, the file's; mid : (3,) int64, the grid point held as 0.
    """

    scale: np.ndarray
    offset: np.ndarray
    mid: np.ndarray

    #: the most grid steps an offset may span: 2**22, so float32 (24-bit significand) rounds it
    #: by at most a quarter of a step
    MAX_STEPS = 1 << 22

    @property
    def origin(self) -> np.ndarray:
        """(3,) float64: the file's coordinates of the point held as (0, 0, 0)."""
        return self.mid * self.scale + self.offset

    def absolute(self, offsets: np.ndarray) -> np.ndarray:
        """(m, 3) float64 file coordinates of (m, 3) float32 offsets, as the file's reader
        computes them (``grid * scale + offset``)."""
        grid = np.rint(np.asarray(offsets, dtype=np.float64) / self.scale) + self.mid
        return grid * self.scale + self.offset


class PointCloud(NamedTuple):
    """A cloud as read from a file.

    points : (n, 3) coordinates, finite, in file order: float32 where the file stores them so
        (PLY ``float``, a float32 array) and, for LAS/LAZ, float32 offsets from ``origin`` on
        the file's grid (``frame``); else float64. Detection is the same whichever frame its
        points are in; ``coordinates`` gives the file's values.
    normals : (n, 3) float32 normals given by the file (not renormalised), or None.
    properties : the file's other per-point values, name -> (n,) array in its own dtype, in file
        order (PLY vertex properties, LAS dimensions, extra text columns); a mapping, which for
        LAS reads them from the file when first asked for (``mslcore.io.las.LasDimensions``).
    format : the input format, one of ``INPUT_FORMATS``.
    las : for LAS/LAZ input, its ``mslcore.io.las.LasSource`` (path and header), from which the
        writer streams its records again, keeping its point format, scale, offset and every
        dimension; None otherwise.
    frame : the ``LocalFrame`` of points held as offsets; None when ``points`` are the file's
        coordinates themselves.
    notes : for PLY input, its header's ``comment`` and ``obj_info`` lines as written (a
        scanner's or a tool's: its name, a georeference offset), less an earlier mslnet run's
        comment, up to 16 KiB of them; a PLY output repeats them before its own. Empty
        otherwise.
    left_out : the names of the file's per-point values that no output carries, said where
        it is read (an ``InputWarning``) and written (JSON ``left_out``, a PLY header
        comment): a PLY vertex element's list properties, a list a point where every output
        holds one value a point. Empty otherwise.
    """

    points: np.ndarray
    normals: np.ndarray | None
    properties: Mapping[str, np.ndarray]
    format: str
    las: object | None = None
    frame: LocalFrame | None = None
    notes: tuple[str, ...] = ()
    left_out: tuple[str, ...] = ()

    @property
    def n_points(self) -> int:
        return int(len(self.points))

    @property
    def origin(self) -> np.ndarray | None:
        """(3,) float64 file coordinates of the point ``points`` hold as 0; None when ``points``
        are the file's coordinates (``LocalFrame.origin``)."""
        return None if self.frame is None else self.frame.origin

    def coordinates(self, rows: slice = slice(None)) -> np.ndarray:
        """(m, 3) coordinates of ``rows`` as the file gives them: ``points[rows]`` itself, or
        for points held as offsets, float64 values equal to the file reader's."""
        points = self.points[rows]
        return points if self.frame is None else self.frame.absolute(points)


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
        raise InputError(_along_one_line(points, float(extent.max())), ErrorCode.DEGENERATE)
    return points


def _along_one_line(points: np.ndarray, scale: float) -> str:
    """Why a cloud whose spread across its main axis is under 1e-6 of its spread along it is
    refused: a line, or parts of a cloud so far apart for their size (two copies of a part
    1e7 apart) that their detail is lost in the extent between them, told apart by the widest
    gap between the points along that axis (over half of it: parts). "All points lie on one
    line" was said of both. On the refusal's path only: one sort of the points' positions."""
    variance, axes = np.linalg.eigh(_scatter_matrix(points, scale))
    across = float(np.sqrt(max(variance[1], 0.0))) * scale
    along = np.sort(points @ axes[:, 2].astype(points.dtype))
    gap, length = float(np.diff(along).max()), float(along[-1] - along[0])
    if gap > 0.5 * length:
        return (
            f"the cloud is parts {gap:.3g} apart, spread {across:.3g} across the line between "
            "them: too far apart for their size to be described together (their "
            "detail under 1e-6 of the extent); detect on each part apart"
        )
    return (
        f"all points lie on one line (they spread {across:.3g} across it, {length:.3g} along "
        "it); a cloud needs a surface"
    )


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

    Past one tile a cloud costs about 38 MB of memory per million points with float32
    coordinates (PLY, LAS/LAZ): 2.3 GiB at 20M points, 5.1 GiB at 100M; 50 MB with float64
    ones (``mslcore.memory``).
    """
    global MAX_POINTS
    if int(limit) < MIN_POINTS:
        raise ValueError(f"the point limit must be >= {MIN_POINTS}, got {limit}")
    MAX_POINTS = int(limit)


def _check_count(count: int, what: str = "the file") -> None:
    limit = _max_points()
    if count > limit:
        raise too_many_points(what, count, limit)
