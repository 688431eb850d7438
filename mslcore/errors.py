"""The one error type users see for bad input (CLI exit code 2, HTTP 400/413/415/422), the
registry of its machine-readable codes, and the shape checks every stage that takes points
starts with.

``ErrorCode`` declares every code an ``InputError`` carries, once: raise sites name a member,
and since it is a ``StrEnum`` the CLI's messages, the job records and the API's problem
documents carry its plain string value. The codes of the worker's own job failures live in
``worker.jobs.FailureCode``, those of the HTTP layer in ``service.errors.ApiCode``; the HTTP
status of each code is declared once, in ``service.errors.STATUS``.
"""

from enum import StrEnum

import numpy as np


class Code(StrEnum):
    """A registry of error codes: each member is its code's string, with a one-line
    ``meaning`` (the API's documentation lists the codes with it)."""

    def __new__(cls, value: str, meaning: str):
        member = str.__new__(cls, value)
        member._value_ = value
        member.meaning = meaning
        return member


class ErrorCode(Code):
    """Why a cloud, a file or an option cannot be processed (``InputError.code``)."""

    BAD_INPUT = "bad_input", "an argument of a wrong type, or a value out of range"
    BAD_NORMALS = "bad_normals", "normals given with the wrong shape or dtype"
    BAD_OPTION = "bad_option", "an output option that does not apply (a viewer, a LAS class)"
    BAD_SHAPE = "bad_shape", "points that are not an (n, 3) array of real numbers"
    DEGENERATE = (
        "degenerate",
        "all points coincide, lie on one line (or are parts too far apart for their size) or within 1e-6: no surface to find edges on",
    )
    EMPTY = "empty", "a file with no points (or a mesh with no geometry)"
    MISSING_NORMALS = "missing_normals", "normals='input' asked for a cloud given without normals"
    NO_FACES = "no_faces", "a mesh without faces to sample (``mesh_sampling='faces'``)"
    NO_NORMALS = "no_normals", "normals='input' asked for an upload that has no normals"
    NO_THIN_BAND = "no_thin_band", "``thin=True`` with a model that has no thin-band head"
    NON_FINITE = "non_finite", "points with NaN, infinite or absurd (beyond +-1e30) coordinates"
    NOT_FOUND = "not_found", "no file at the path given (in the API: no such job, or no such path)"
    TOO_FEW_POINTS = "too_few_points", "fewer points than the stage needs"
    TOO_LARGE = "too_large", "more points or bytes than are accepted, or than memory holds"
    TOO_MANY_POINTS = (
        "too_many_points",
        (
            "more points than the endpoint accepts (MSLNET_MAX_POINTS; POST /v1/detect: "
            "MSLNET_DETECT_MAX_POINTS)"
        ),
    )
    TRUNCATED = "truncated", "a file shorter than its header says"
    UNKNOWN_FORMAT = "unknown_format", "a format that neither the extension nor the content tells"
    UNREADABLE = "unreadable", "a file not valid in its format (a bad header, a corrupt record)"
    UNSUPPORTED_OUTPUT = "unsupported_output", "an output format that cannot be written here"


class InputWarning(UserWarning):
    """Something of an input that is read but not carried to the outputs; the message is one
    line saying what (``mslnet detect`` prints it as ``mslnet: warning: ...``)."""


class InputError(ValueError):
    """A point cloud or file that cannot be processed; the message is one line saying why.

    code : ErrorCode
        the machine-readable reason (a plain string in JSON: ``ErrorCode`` is a ``StrEnum``);
        its string value is accepted too, any other string raises ``ValueError``, so no code
        outside the registry reaches a client.
    """

    def __init__(self, message: str, code: ErrorCode = ErrorCode.BAD_INPUT) -> None:
        super().__init__(message)
        self.code = ErrorCode(code)

    def renamed(self, name: str, shown: str) -> "InputError":
        """The same error naming the file ``shown`` where it said ``name`` (a server-side file
        name, e.g. an upload's temporary one, replaced by the name the client gave it)."""
        return InputError(
            str(self).replace(repr(name), repr(shown)).replace(name, shown), self.code
        )


def too_many_points(what: str, count: int, limit: int) -> InputError:
    """The "too_large" refusal of a file that declares more than ``limit`` points, saying how
    to take it (every reader words it alike)."""
    return InputError(
        f"{what} declares {count} points; at most {limit} are accepted here (mslnet detect "
        "--max-points N raises the limit)",
        ErrorCode.TOO_LARGE,
    )


def as_points(points, *, min_points: int = 1, keep_float32: bool = False) -> np.ndarray:
    """Check that ``points`` is an (n, 3) array of finite real numbers, n >= min_points.

    Returns a contiguous float64 array (a view where nothing changes); with ``keep_float32``,
    float32 points stay float32 (for callers that widen the rows they compute with: half the
    bytes of a cloud's largest array, the same answers, as every float32 value is exact in
    float64). Raises InputError with code "bad_shape" (not (n, 3) real numbers),
    "too_few_points" or "non_finite".
    """
    try:
        points = np.asarray(points)
    except Exception as error:  # ragged lists and other non-arrays
        raise InputError(
            f"points are not an array of numbers ({type(error).__name__})", ErrorCode.BAD_SHAPE
        ) from None
    if points.dtype.kind not in "biuf" or points.ndim != 2 or points.shape[1] != 3:
        raise InputError(
            f"points must be an (n, 3) array of numbers, got shape {points.shape} of "
            f"{points.dtype}",
            ErrorCode.BAD_SHAPE,
        )
    if len(points) < min_points:
        raise InputError(
            f"the cloud has {len(points)} points; at least {min_points} are needed",
            ErrorCode.TOO_FEW_POINTS,
        )
    dtype = np.float32 if keep_float32 and points.dtype == np.float32 else np.float64
    points = np.ascontiguousarray(points, dtype=dtype)
    if not np.isfinite(points).all():
        bad = int(np.count_nonzero(~np.isfinite(points).all(axis=1)))
        raise InputError(
            f"{bad} points have NaN or infinite coordinates; remove them and retry",
            ErrorCode.NON_FINITE,
        )
    return points
