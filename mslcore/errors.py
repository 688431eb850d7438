"""The one error type users see for bad input (CLI exit code 2, HTTP 400/415/422)."""


class InputError(ValueError):
    """A point cloud or file that cannot be processed; the message is one line saying why.

    code : a short machine-readable reason, e.g. "unreadable", "unknown_format", "non_finite",
        "too_few_points", "degenerate".
    """

    def __init__(self, message: str, code: str = "bad_input") -> None:
        super().__init__(message)
        self.code = code
