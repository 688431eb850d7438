"""The ``mslnet`` command line: detect, train, threshold, ensemble, bench, eval, plus the
subcommands of installed packages (``serve``, ``worker``) found through the ``mslnet.commands``
entry-point group.

One module per family of commands (``detect``, ``train``, ``eval``); each imports what it runs
only when it runs, so ``mslnet --help`` answers fast, torch loads only when a model is needed,
and ``mslnet detect`` never loads the training or evaluation harness.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from contextlib import nullcontext

from mslcore.cli.common import (
    EXIT_FAILED,
    Terminated,
    fail,
    forgiving_stderr,
    terminations_raised,
)
from mslcore.cli.detect import add_detect
from mslcore.cli.eval import add_bench, add_eval
from mslcore.cli.train import add_ensemble, add_threshold, add_train
from mslcore.errors import InputWarning

__all__ = ["build_parser", "exit_for_interruption", "main"]


def _plugins(sub) -> None:
    """Subcommands contributed by other installed packages (the service and the worker)."""
    from importlib.metadata import entry_points

    for entry in entry_points(group="mslnet.commands"):
        try:
            entry.load()(sub)
        except ImportError:  # a plugin whose extra dependencies are missing stays out of the way
            continue


def build_parser() -> argparse.ArgumentParser:
    """The ``mslnet`` parser with every subcommand; each sets ``func``, which runs it."""
    from mslcore import __version__

    parser = argparse.ArgumentParser(
        prog="mslnet", description="Sharp-feature detection for point clouds (MSL-Net)."
    )
    parser.add_argument("--version", action="version", version=f"mslnet {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_detect(sub)
    add_train(sub)
    add_threshold(sub)
    add_ensemble(sub)
    add_bench(sub)
    add_eval(sub)
    _plugins(sub)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """An ``InputWarning`` as one line, ``mslnet: warning: <what>``; any other as Python
    shows it."""
    if issubclass(category, InputWarning):
        text = str(message).replace("\r", "\\r").replace("\n", "\\n")
        try:
            print(f"mslnet: warning: {text}", file=sys.stderr)
        except OSError:
            pass
        return
    _SHOW_WARNING(message, category, filename, lineno, file, line)


_SHOW_WARNING = warnings.showwarning


def main(argv: list[str] | None = None) -> int:
    """Run ``mslnet``; returns the exit status (every failure is one line on stderr)."""
    args = build_parser().parse_args(argv)
    # numpy's floating-point warnings (an overflow on a hostile mesh, say) are not for the
    # user: what goes wrong is answered by the one-line error that follows, if any
    warnings.filterwarnings("ignore", category=RuntimeWarning)
    warnings.showwarning = _show_warning
    own = getattr(args, "own_signals", False)
    try:
        with (
            terminations_raised() if own else nullcontext(),
            forgiving_stderr() if own else nullcontext(),
        ):
            return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return fail("interrupted", 130)
    except Terminated as stop:  # a half-written output was deleted on the way here
        return fail(f"terminated ({stop})", 128 + stop.signum)
    except MemoryError:
        return fail("out of memory; lower --target-points or split the cloud", EXIT_FAILED)
    except Exception as exc:  # the last line of defence: one line, never a traceback
        interrupted = exit_for_interruption(exc)
        if interrupted is not None:
            return interrupted
        return fail(f"unexpected {type(exc).__name__}: {exc}", EXIT_FAILED)


def exit_for_interruption(exc: BaseException) -> int | None:
    """The exit status of an interrupt that reached ``main`` wrapped in another exception (its
    one line printed), or None when ``exc`` holds none.

    A signal's handler that runs inside a compiled kernel's dispatcher (numba) raises there,
    and the dispatcher reports a ``SystemError`` ("returned a result with an exception set")
    whose cause is the ``KeyboardInterrupt`` or ``Terminated``: Ctrl-C or SIGTERM all the same.
    """
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, KeyboardInterrupt):
            return fail("interrupted", 130)
        if isinstance(exc, Terminated):
            return fail(f"terminated ({exc})", 128 + exc.signum)
        exc = exc.__cause__ or exc.__context__
    return None
