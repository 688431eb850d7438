"""What ``write_atomically`` (every result and curves writer, ``mslnet detect -o``) does with a
target that is not a plain file: a symbolic link is written through, its target replaced and
the link kept; a FIFO or device is refused with one line, not replaced by a regular file (as
root, ``-o /dev/null`` replaced /dev/null itself)."""

import os
import subprocess
import sys

import numpy as np
import pytest

from mslcore.io import write_atomically
from tests.io_files import cube_points


def test_a_symlink_is_written_through(tmp_path):
    target = tmp_path / "real.bin"
    target.write_bytes(b"old")
    link = tmp_path / "link.bin"
    link.symlink_to(target.name)
    write_atomically(link, lambda stream: stream.write(b"new"))
    assert link.is_symlink() and target.read_bytes() == b"new"


def test_a_fifo_is_refused_and_kept(tmp_path):
    fifo = tmp_path / "pipe.bin"
    os.mkfifo(fifo)
    with pytest.raises(OSError, match="not a regular file"):
        write_atomically(fifo, lambda stream: stream.write(b"new"))
    assert fifo.is_fifo()
    assert [p.name for p in tmp_path.iterdir()] == ["pipe.bin"]  # no temporary left


def test_mslnet_detect_into_a_fifo_is_one_line_and_exit_2(tmp_path):
    points, _ = cube_points(2000, 0)
    source = tmp_path / "a.xyz"
    np.savetxt(source, points, fmt="%.6f")
    fifo = tmp_path / "out.ply"
    os.mkfifo(fifo)
    run = subprocess.run(
        [sys.executable, "-m", "mslcore.cli", "detect", str(source), "-o", str(fifo), "-q"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip().count("\n") == 0 and "not a regular file" in run.stderr
    assert fifo.is_fifo()
