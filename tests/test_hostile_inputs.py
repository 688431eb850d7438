"""Hostile headers: a file whose header claims more than the file holds is refused before anything
is allocated, by ``read_cloud`` and ``inspect_cloud`` (an ``InputError``) and by ``mslnet detect``
(exit 2), within seconds and a bounded memory.

The readers run in a child process (``tests.sandbox``) with a capped address space, timed and
with their peak memory measured, so a reader that believes a header fails the test instead of
hanging the suite or exhausting the machine.
"""

from __future__ import annotations

import subprocess
import sys
import time
import zipfile

import laspy
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from mslcore import io
from tests import hostile_files as hf
from tests.sandbox import MEMORY_ERROR_TEXT, Sandbox

MODES = ("read", "inspect")
MiB = 1 << 20
#: peak memory a reader may add while refusing (or reading) a file of a few kB
SMALL_FILE_PEAK = 64 * MiB
FAST = 5.0  # seconds


@pytest.fixture(scope="module")
def sandbox():
    box = Sandbox()
    box.start()
    yield box
    box.stop()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("valid")
    return {kind: hf.make(kind, folder) for kind in hf.KINDS}


def assert_refused(answer: dict, what: str) -> None:
    assert answer["outcome"] == "input_error", f"{what}: {answer}"
    assert MEMORY_ERROR_TEXT not in answer["message"], f"{what}: allocated before checking"
    assert "\n" not in answer["message"]
    assert answer["seconds"] < FAST, f"{what}: {answer}"
    assert answer["peak_growth"] < SMALL_FILE_PEAK, f"{what}: {answer}"


def assert_handled(answer: dict, what: str) -> None:
    """Read or refused cleanly; never a crash, a hang or the address-space cap."""
    assert answer["outcome"] in ("ok", "input_error"), f"{what}: {answer}"
    if answer["outcome"] == "input_error":
        assert MEMORY_ERROR_TEXT not in answer["message"], f"{what}: allocated before checking"
    assert answer["seconds"] < FAST and answer["peak_growth"] < SMALL_FILE_PEAK, f"{what}: {answer}"


def mslnet_detect(path, out, timeout: float = 120):
    start = time.monotonic()
    run = subprocess.run(
        [sys.executable, "-m", "mslcore.cli", "detect", str(path), "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return run, time.monotonic() - start


# ----------------------------------------------------------------------- the files of issue 11


def test_the_227_byte_las_of_issue_11_is_refused_at_once(sandbox, tmp_path):
    path = tmp_path / "hostile.las"
    path.write_bytes(hf.hostile_las_227())
    assert path.stat().st_size == 227
    for mode in MODES:
        answer = sandbox.call(path, mode)
        assert_refused(answer, mode)
        assert answer["code"] == "unreadable" and "4294967295 variable-length" in answer["message"]
    run, seconds = mslnet_detect(path, tmp_path / "out.ply")
    assert run.returncode == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "variable-length records" in lines[0] and "Traceback" not in lines[0]
    assert seconds < 60 and not (tmp_path / "out.ply").exists()


def test_an_npz_bomb_is_inspected_without_decompressing(sandbox, tmp_path):
    # 480 MB of zeros in 0.47 MB: inspection reads the member's NPY header, never the array
    path = hf.npz_bomb(tmp_path / "bomb.npz", 20_000_000)
    assert path.stat().st_size < 1 * MiB
    answer = sandbox.call(path, "inspect")
    assert answer["outcome"] == "ok" and answer["n_points"] == 20_000_000, answer
    assert answer["peak_growth"] < 16 * MiB and answer["seconds"] < 1.0, answer


@pytest.mark.parametrize(
    ("make", "code"),
    [(hf.npz_lzma, "unreadable"), (hf.npz_many_members, "too_large")],
    ids=["lzma-member", "5000-members"],
)
def test_archives_numpy_never_writes_are_refused(sandbox, tmp_path, make, code):
    path = make(tmp_path / "odd.npz")
    for mode in MODES:
        answer = sandbox.call(path, mode)
        assert_refused(answer, mode)
        assert answer["code"] == code


def test_a_member_claiming_more_than_deflate_can_is_refused(sandbox, files, tmp_path):
    data = files["npz_deflated"].read_bytes()
    field = next(f for f in hf.fields("npz_deflated", data) if f.name == "member_uncompressed_size")
    compressed = zipfile.ZipFile(files["npz_deflated"]).getinfo("points.npy").compress_size
    path = tmp_path / "ratio.npz"
    path.write_bytes(hf.patch(data, field, compressed * 2000))
    for mode in MODES:
        answer = sandbox.call(path, mode)
        assert_refused(answer, mode)
        assert "deflate cannot" in answer["message"]


def test_a_laz_layer_size_beyond_its_chunk_is_refused_not_an_abort(sandbox, files, tmp_path):
    # a layered (point format 6) chunk: the table offset, the first point raw (30 bytes), its
    # count, then one size per layer; lazrs allocated the Z layer's 2.7 GB and aborted
    data = bytearray(files["laz"].read_bytes())
    z_layer = int.from_bytes(data[96:100], "little") + 8 + 30 + 4 + 4
    data[z_layer + 3] = 0xA3
    path = tmp_path / "layer.laz"
    path.write_bytes(bytes(data))
    answer = sandbox.call(path, "read")
    assert_refused(answer, "read")
    assert answer["code"] == "unreadable" and "bytes of layers" in answer["message"]


def test_las_extra_bytes_normals_are_seen_by_the_inspection(tmp_path):
    points, normals = hf.cube()
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = np.array([0.001] * 3), np.zeros(3)
    header.add_extra_dims(
        [laspy.ExtraBytesParams(name, np.float32) for name in ("NormalX", "NormalY", "NormalZ")]
    )
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.NormalX, las.NormalY, las.NormalZ = normals.T.astype(np.float32)
    las.write(str(tmp_path / "normals.las"))
    assert io.inspect_cloud(tmp_path / "normals.las").has_normals
    assert io.read_cloud(tmp_path / "normals.las").normals is not None
    assert not io.inspect_cloud(hf.make("las", tmp_path)).has_normals


# ------------------------------------------------------------- property tests: mutated headers


@pytest.fixture(scope="module")
def mutant_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("mutants")


def test_over_claiming_headers_are_refused_by_both_readers(sandbox, files, mutant_dir):
    def check(kind, what, path):
        assert_refused(sandbox.call(path, "read"), f"{kind} {what} (read)")
        # an ascii PLY's rows and a LAZ file's points have no fixed size: the header alone
        # bounds them from below only, and the full read (the worker's) finds the rest
        inspect = assert_handled if kind in ("ply_ascii", "laz") else assert_refused
        inspect(sandbox.call(path, "inspect"), f"{kind} {what} (inspect)")

    hf.check_mutants(hf.over_claims(files), mutant_dir, check, examples=80)


def test_any_header_bytes_are_read_or_refused_cleanly(sandbox, files, mutant_dir):
    def check(kind, what, path):
        for mode in MODES:
            assert_handled(sandbox.call(path, mode), f"{kind} {what} ({mode})")

    hf.check_mutants(hf.byte_mutants(files), mutant_dir, check, examples=80)


def test_over_claiming_headers_make_mslnet_detect_exit_2(files, mutant_dir):
    @settings(max_examples=4, deadline=None, suppress_health_check=list(HealthCheck))
    @given(hf.over_claims(files))
    def check(mutant):
        kind, data, what = mutant
        path = hf.write_mutant(mutant_dir, kind, data)
        run, seconds = mslnet_detect(path, mutant_dir / "out.ply")
        assert run.returncode == 2, f"{kind} {what}: {run.stderr[-500:]}"
        assert len(run.stderr.strip().splitlines()) == 1 and "Traceback" not in run.stderr
        assert seconds < 60, f"{kind} {what}: {seconds:.1f} s"

    check()
