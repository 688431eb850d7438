"""The one error type users see for bad input (CLI exit code 2, HTTP 400/415/422), and the
shape checks every stage that takes points starts with."""

import numpy as np


class InputError(ValueError):
    """A point cloud or file that cannot be processed; the message is one line saying why.

    code : a short machine-readable reason, e.g. "unreadable", "unknown_format", "non_finite",
        "too_few_points", "degenerate".
    """

    def __init__(self, message: str, code: str = "bad_input") -> None:
        super().__init__(message)
        self.code = code

    def renamed(self, name: str, shown: str) -> "InputError":
        """The same error naming the file ``shown`` where it said ``name`` (a server-side file
        name, e.g. an upload's temporary one, replaced by the name the client gave it)."""
        return InputError(
            str(self).replace(repr(name), repr(shown)).replace(name, shown), self.code
        )


def as_points(points, *, min_points: int = 1) -> np.ndarray:
    """Check that ``points`` is an (n, 3) array of finite real numbers, n >= min_points.

    Returns a contiguous float64 copy (or view). Raises InputError with code "bad_shape" (not
    (n, 3) real numbers), "too_few_points" or "non_finite".
    """
    try:
        points = np.asarray(points)
    except Exception as error:  # ragged lists and other non-arrays
        raise InputError(
            f"points are not an array of numbers ({type(error).__name__})", "bad_shape"
        ) from None
    if points.dtype.kind not in "biuf" or points.ndim != 2 or points.shape[1] != 3:
        raise InputError(
            f"points must be an (n, 3) array of numbers, got shape {points.shape} of "
            f"{points.dtype}",
            "bad_shape",
        )
    if len(points) < min_points:
        raise InputError(
            f"the cloud has {len(points)} points; at least {min_points} are needed",
            "too_few_points",
        )
    points = np.ascontiguousarray(points, dtype=np.float64)
    if not np.isfinite(points).all():
        bad = int(np.count_nonzero(~np.isfinite(points).all(axis=1)))
        raise InputError(
            f"{bad} points have NaN or infinite coordinates; remove them and retry", "non_finite"
        )
    return points
