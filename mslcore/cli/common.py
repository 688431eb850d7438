"""What the ``mslnet`` commands share: exit statuses, argument types, the one-line error, and
how a command is registered.

Nothing here imports the pipeline or a harness, so building the parser stays fast.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def positive_int(text: str) -> int:
    """argparse ``type``: an integer above 0."""
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def positive_float(text: str) -> float:
    """argparse ``type``: a number above 0."""
    value = float(text)
    if not value > 0.0:  # NaN too
        raise argparse.ArgumentTypeError(f"expected a number above 0, got {text}")
    return value


def positive_ints(text: str) -> tuple[int, ...]:
    """argparse ``type``: a comma list of integers above 0 (``128,64,32``)."""
    try:
        values = tuple(int(part) for part in text.split(","))
    except ValueError:
        values = ()
    if not values or min(values) <= 0:
        raise argparse.ArgumentTypeError(
            f"expected a comma list of positive integers, got {text!r}"
        )
    return values


def probability(text: str) -> float:
    """argparse ``type``: a number in [0, 1]."""
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a value in [0, 1], got {text}")
    return value


def missing_model(*paths) -> str:
    """The one-line reason when a checkpoint named on the command line is not a file ("" when
    every one is, None ones skipped): said before torch loads, which takes seconds."""
    for path in paths:
        if path is not None and not os.path.isfile(path):
            return f"model file not found: {path}"
    return ""


def fail(message: str, code: int) -> int:
    """Print ``mslnet: error: <message>`` on stderr (one line, never a traceback); return code.

    Line breaks in the message (a file name may hold them) are printed escaped, as repr does.
    """
    message = str(message).replace("\r", "\\r").replace("\n", "\\n")
    try:
        print(f"mslnet: error: {message}", file=sys.stderr)
    except OSError:  # no one reads stderr any more (a closed pipe): the status still tells
        pass
    return code


def unwritable(path) -> str:
    """Why ``path`` cannot be written ("" when, as far as can be told before the work, it can):
    its folder is missing, is not a folder or is read-only (an atomic write puts its temporary
    file there), or the path is a folder. Checked at the door by the commands whose work takes
    minutes to hours (train, ensemble, threshold), so none is lost to a typo in ``-o``."""
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        why = "does not exist" if not folder.exists() else "is not a folder"
        return f"cannot write {path}: its folder {folder} {why}"
    if not os.access(folder, os.W_OK):
        return f"cannot write {path}: its folder {folder} is read-only"
    if path.is_dir():
        return f"cannot write {path}: it is a folder"
    return ""


class Terminated(BaseException):
    """SIGTERM or SIGHUP arrived: raised in the main thread, like ``KeyboardInterrupt`` for
    SIGINT, so what is being written is deleted on the way out (``write_atomically``), not left
    as a temporary file beside the output. Not an ``Exception``: no ``except Exception`` takes it.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


#: the signals ``Terminated`` stands for; exit status 128 + the signal's number, as a shell reports
TERMINATING_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


@contextmanager
def terminations_raised():
    """Within it, SIGTERM and SIGHUP raise ``Terminated`` in this process (the command's own);
    the handlers before it are put back on the way out (``main`` called in a process of its own,
    a test's, leaves that process as it was). Outside the main thread, which alone may set
    handlers, it changes nothing.

    A process forked from it (shape generation's workers) still dies of the signal as it
    would have: the handler checks whose process it runs in, so a pool's ``terminate()`` ends its
    workers quietly rather than with a ``Terminated`` traceback each.
    """
    if threading.current_thread() is not threading.main_thread():  # only it may set handlers
        yield
        return
    owner = os.getpid()

    def _raise(signum, _frame):
        if os.getpid() != owner:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        raise Terminated(signum)

    before = {signum: signal.signal(signum, _raise) for signum in TERMINATING_SIGNALS}
    try:
        yield
    finally:
        for signum, handler in before.items():
            signal.signal(signum, handler)


class _ForgivingStream:
    """A text stream that, once a write or flush fails (``EPIPE``: ``2>&1 | head -1`` read its
    line and left; ``EIO``: the terminal is gone), drops what follows and points its file
    descriptor at ``/dev/null``, so the interpreter's last flush fails no more than the command
    does. Diagnostics that cannot be shown must not end the work they describe."""

    def __init__(self, stream) -> None:
        self._stream, self.broken = stream, False

    def write(self, text: str) -> int:
        if not self.broken:
            try:
                return self._stream.write(text)
            except OSError:
                self._break()
        return len(text)

    def flush(self) -> None:
        if not self.broken:
            try:
                self._stream.flush()
            except OSError:
                self._break()

    def _break(self) -> None:
        self.broken = True
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)
        except (OSError, ValueError):  # a stream without a descriptor: nothing to repoint
            pass

    def __getattr__(self, name: str):  # isatty, fileno, encoding, ...: the stream's own
        return getattr(self._stream, name)


@contextmanager
def forgiving_stderr():
    """Within it, ``sys.stderr`` (progress bars, summaries, the one-line errors) never raises:
    a reader that closed the pipe costs the messages, not the run (``_ForgivingStream``)."""
    before = sys.stderr
    sys.stderr = _ForgivingStream(before)
    try:
        yield
    finally:
        sys.stderr = before


def command_line() -> str:
    """The command as typed, for the provenance a model card or a results file records."""
    return " ".join(["mslnet", *sys.argv[1:]])


def add_command(
    sub, name: str, run: Callable[[argparse.Namespace], int], *, summary: str, description: str
) -> argparse.ArgumentParser:
    """Register subcommand ``name`` whose parsed arguments go to ``run``; returns its parser
    for the command's own arguments.

    Such a command runs with SIGTERM and SIGHUP raised as ``Terminated`` and a stderr that
    never raises (``own_signals``: ``terminations_raised``, ``forgiving_stderr``); a plugin's
    (``serve``, ``worker``) keeps the signals and streams it sets itself.
    """
    parser = sub.add_parser(name, help=summary, description=description)
    parser.set_defaults(func=run, own_signals=True)
    return parser


def add_generation_options(parser: argparse.ArgumentParser) -> None:
    """--workers and --quiet, for the commands that generate shapes."""
    parser.add_argument(
        "--workers", type=positive_int, default=2, help="shape-generation processes"
    )
    parser.add_argument("-q", "--quiet", action="store_true")
