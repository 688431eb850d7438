"""What the ``mslnet`` commands share: exit statuses, argument types, the one-line error, and
how a command is registered.

Nothing here imports the pipeline or a harness, so building the parser stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def positive_int(text: str) -> int:
    """argparse ``type``: an integer above 0."""
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def probability(text: str) -> float:
    """argparse ``type``: a number in [0, 1]."""
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a value in [0, 1], got {text}")
    return value


def fail(message: str, code: int) -> int:
    """Print ``mslnet: error: <message>`` on stderr (one line, never a traceback); return code.

    Line breaks in the message (a file name may hold them) are printed escaped, as repr does.
    """
    message = str(message).replace("\r", "\\r").replace("\n", "\\n")
    print(f"mslnet: error: {message}", file=sys.stderr)
    return code


def command_line() -> str:
    """The command as typed, for the provenance a model card or a results file records."""
    return " ".join(["mslnet", *sys.argv[1:]])


def add_command(
    sub, name: str, run: Callable[[argparse.Namespace], int], *, summary: str, description: str
) -> argparse.ArgumentParser:
    """Register subcommand ``name`` whose parsed arguments go to ``run``; returns its parser
    for the command's own arguments."""
    parser = sub.add_parser(name, help=summary, description=description)
    parser.set_defaults(func=run)
    return parser


def add_generation_options(parser: argparse.ArgumentParser) -> None:
    """--workers and --quiet, for the commands that generate shapes."""
    parser.add_argument(
        "--workers", type=positive_int, default=2, help="shape-generation processes"
    )
    parser.add_argument("-q", "--quiet", action="store_true")
