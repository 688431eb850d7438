"""What ``write_atomically`` (every result and curves writer, ``mslnet detect -o``) does with a
target that is not a plain file: a symbolic link is written through, its target replaced and
the link kept; a FIFO or device is refused with one line, not replaced by a regular file (as
root, ``-o /dev/null`` replaced /dev/null itself). And with a write cut short: SIGTERM
mid-write deletes the temporary file (it stayed beside the output, as large as the output)."""

import os
import signal
import subprocess
import sys
import textwrap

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


_SLOW_WRITE = textwrap.dedent(
    """
    import sys, time
    from mslcore.cli.common import Terminated, terminations_raised
    from mslcore.io import write_atomically

    def write(stream):
        stream.write(b"half")
        stream.flush()
        print("writing", flush=True)
        time.sleep(30)

    try:
        with terminations_raised():
            write_atomically(sys.argv[1], write)
    except Terminated as stop:
        sys.exit(128 + stop.signum)
    """
)


def test_sigterm_mid_write_leaves_no_temporary_file(tmp_path):
    writer = subprocess.Popen(
        [sys.executable, "-c", _SLOW_WRITE, str(tmp_path / "out.ply")],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert writer.stdout.readline() == "writing\n"
    assert len(list(tmp_path.iterdir())) == 1  # the temporary file, beside the output
    writer.send_signal(signal.SIGTERM)
    assert writer.wait(timeout=10) == 128 + signal.SIGTERM
    assert list(tmp_path.iterdir()) == []


def test_mslnet_detect_sigtermed_is_one_line_and_exit_143(tmp_path):
    points, _ = cube_points(10000, 0)
    source = tmp_path / "a.npy"
    np.save(source, points)
    run = subprocess.Popen(
        [sys.executable, "-m", "mslcore.cli", "detect", str(source), "-o", str(tmp_path / "o.ply")],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert run.stderr.read(1)  # the progress bar: the detection is under way
    run.send_signal(signal.SIGTERM)
    assert run.wait(timeout=30) == 128 + signal.SIGTERM
    last = run.stderr.read().strip().splitlines()[-1]
    assert last.endswith("mslnet: error: terminated (SIGTERM)"), last
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy"]
