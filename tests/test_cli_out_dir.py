"""``mslnet detect --out-dir`` refuses, with one line and exit 2 before any work, what would
lose a file silently or fail with a traceback-like line: a folder that cannot be made, two
inputs written to one output, an output that is its own input."""

import subprocess
import sys

import numpy as np
import pytest

from tests.io_files import cube_points


def mslnet(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "mslcore.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


@pytest.fixture()
def cloud(tmp_path):
    points, _ = cube_points(2000, 0)
    path = tmp_path / "a.xyz"
    np.savetxt(path, points, fmt="%.6f")
    return path


def _one_line(run):
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mslnet: error: "), run.stderr
    assert "unexpected" not in lines[0], lines[0]
    return lines[0]


def test_an_out_dir_that_is_a_file_is_a_bad_input(cloud, tmp_path):
    (tmp_path / "taken").write_text("not a folder")
    for where in (tmp_path / "taken", tmp_path / "taken" / "sub"):
        run = mslnet("detect", cloud, "--out-dir", where, "-q")
        assert run.returncode == 2, run.stderr
        assert "cannot create --out-dir" in _one_line(run)


def test_two_inputs_with_one_output_name_are_refused_before_any_work(cloud, tmp_path):
    other = tmp_path / "b"
    other.mkdir()
    second = other / "a.npy"
    np.save(second, np.loadtxt(cloud))
    run = mslnet("detect", cloud, second, "--out-dir", tmp_path / "out", "--format", "json")
    assert run.returncode == 2, run.stderr
    assert "would both be written to" in _one_line(run)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_an_output_that_is_its_own_input_is_refused_and_the_input_kept(tmp_path):
    points, _ = cube_points(2000, 0)
    path = tmp_path / "a.ply"
    header = "ply\nformat ascii 1.0\nelement vertex 2000\n"
    header += "property float x\nproperty float y\nproperty float z\nend_header\n"
    path.write_text(header + "\n".join(" ".join(f"{v:.6f}" for v in p) for p in points) + "\n")
    before = path.read_bytes()
    run = mslnet("detect", "a.ply", "--out-dir", ".", "-q", cwd=tmp_path)
    assert run.returncode == 2, run.stderr
    assert "is an input" in _one_line(run)
    assert path.read_bytes() == before
