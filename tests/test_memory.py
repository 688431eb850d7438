"""A cloud beyond the memory left is refused with one line before it is read, not killed by the
kernel: the estimate stays under every measured peak, the cgroup files of containers are read,
and the command line refuses a scan this machine cannot hold."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from mslcore import memory
from mslcore.errors import InputError

# (points, tile points, peak RSS in MiB) measured by ``bench/scale.py`` and ``/usr/bin/time -v
# mslnet detect`` (BENCHMARKS.md): the estimate is a lower bound of each
# (float32 PLY inputs from 10M on, "Coordinates at the precision they came in")
MEASURED = [
    (100_000, 1_000_000, 603),
    (1_000_000, 1_000_000, 1_433),
    (10_000_000, 1_000_000, 1_988),
    (20_000_000, 1_000_000, 2_356),
    (100_000_000, 1_000_000, 5_246),
]
#: LAZ in and out (coordinates held as float32 offsets, with a few exact copies: "Exact copies
#: gathered in place"), a 300M-point LAS with copies and float64 coordinates (a 20M-point NPY,
#: PLY out, before "Coordinates at the precision they came in") peak higher: the bound, with
#: the copies' maps where there are copies, stays under them too; (points, tile points,
#: copies, peak RSS in MiB)
MEASURED_LAZ_AND_FLOAT64 = [
    (20_000_000, 1_000_000, True, 2_542),
    (300_000_000, 1_000_000, True, 18_078),
    (20_000_000, 1_000_000, False, 3_408),
]
#: the same points as float32 and as float64 NPY, NPZ out ("float64 coordinates, counted"):
#: (points, tile points, float64, peak RSS in MiB)
MEASURED_BY_WIDTH = [
    (10_000_000, 1_000_000, False, 1_988),
    (10_000_000, 1_000_000, True, 2_115),
    (20_000_000, 1_000_000, False, 2_381),
    (20_000_000, 1_000_000, True, 2_653),
]


#: a noisy 10M-point scan seen 256 times coarser and two of it side by side, each as a copy by
#: cubes, and the scan as a preview of 1.5M points, simplified whole (float32 NPY, NPZ out;
#: "A preview made of a copy by cubes"): (points, preview points, peak RSS in MiB)
MEASURED_PREVIEWS = [(10_000_000, 39_062, 1_778), (20_000_000, 78_125, 1_960)]
MEASURED_PREVIEWS += [(100_000_000, 39_062, 7_036), (10_000_000, 1_500_000, 2_322)]


@pytest.mark.parametrize("n, target, peak_mib", MEASURED_PREVIEWS)
def test_the_need_of_a_preview_is_below_its_measured_peaks(n, target, peak_mib):
    need = memory.needed_bytes(n, 1_000_000, preview=target) / 2**20
    assert 0.65 * peak_mib < need < peak_mib  # 100M: 67 % (a copy's step grows faster there)


def test_a_preview_far_smaller_than_its_cloud_needs_what_its_tiles_need_not_the_cloud():
    """A copy by cubes is made a block at a time and the outliers are tested tile by tile: a
    500M-point scan seen as 40,000 points needs a fifth of its simplification whole."""
    n, tile, target = 500_000_000, 1_000_000, 40_000
    need = memory.needed_bytes(n, tile, preview=target)
    assert need < memory.needed_bytes(n, tile) < memory.PREVIEW_PER_POINT * n
    assert need < 0.2 * memory.PREVIEW_PER_POINT * n


@pytest.mark.parametrize("n, tile, peak_mib", MEASURED)
def test_the_need_is_below_every_measured_peak(n, tile, peak_mib):
    assert 0.75 * peak_mib < memory.needed_bytes(n, tile) / 2**20 < peak_mib


@pytest.mark.parametrize("n, tile, float64, peak_mib", MEASURED_BY_WIDTH)
def test_the_need_is_below_the_peaks_of_float32_and_float64_coordinates(n, tile, float64, peak_mib):
    assert 0.75 * peak_mib < memory.needed_bytes(n, tile, float64=float64) / 2**20 < peak_mib


@pytest.mark.parametrize("n, tile, copies, peak_mib", MEASURED_LAZ_AND_FLOAT64)
def test_the_need_is_below_the_peaks_of_laz_and_float64_clouds(n, tile, copies, peak_mib):
    assert memory.needed_bytes(n, tile, copies=copies) / 2**20 < peak_mib


@pytest.mark.parametrize(
    "files, room",
    [
        ({"memory.max": "max", "memory.current": "100"}, None),  # v2, no limit
        (
            {
                "memory.max": "1000000",
                "memory.current": "700000",
                "memory.stat": "file 9\ninactive_file 200000\n",
            },
            500_000,
        ),
        (
            {
                "memory/memory.limit_in_bytes": "9223372036854771712",  # v1, no limit
                "memory/memory.usage_in_bytes": "5",
            },
            None,
        ),
        (
            {
                "memory/memory.limit_in_bytes": "2000000",
                "memory/memory.usage_in_bytes": "1500000",
                "memory/memory.stat": "total_inactive_file 100000\n",
            },
            600_000,
        ),
    ],
    ids=["v2-unlimited", "v2-limited", "v1-unlimited", "v1-limited"],
)
def test_a_containers_limit_less_what_it_cannot_reclaim_is_what_is_left(
    tmp_path, monkeypatch, files, room
):
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    monkeypatch.setattr(memory, "_CGROUP", tmp_path)
    assert memory._cgroup_room() == room
    if room is not None:
        assert memory.available_bytes() <= room
        with pytest.raises(InputError, match="GiB is left") as caught:
            memory.check_memory(10_000_000, 1_000_000, resident=0)
        assert caught.value.code == "too_large"


def test_a_cloud_found_to_hold_copies_is_asked_again_with_their_maps(tmp_path, monkeypatch):
    """The header cannot tell of exact copies: once ``detect`` finds them it checks the memory
    again with their maps, so with no room left a cloud with copies is refused, the same cloud
    without them (no second check) detected."""
    from mslcore import detect

    n = 3_000
    assert memory.needed_bytes(n, 1_000, copies=True) == (
        memory.needed_bytes(n, 1_000) + memory.COPIES_PER_POINT * n
    )
    (tmp_path / "memory.max").write_text("1000")
    (tmp_path / "memory.current").write_text("1000")  # a container with no room left
    monkeypatch.setattr(memory, "_CGROUP", tmp_path)
    monkeypatch.setattr(memory, "_resident_bytes", lambda: 0)  # as if it held nothing yet
    rng = np.random.default_rng(0)
    points = rng.random((n, 3)) * [1.0, 1.0, 0.01]
    assert detect(points).n_points == n
    with pytest.raises(
        InputError, match=r"3100 points \(float64, some of them exact copies\) need"
    ) as no:
        detect(np.vstack([points, points[:100]]))
    assert no.value.code == "too_large"


def _write_cloud(path, points: np.ndarray) -> None:
    """``points`` as the file ``path`` names, written by its format's own library."""
    import laspy
    import pye57

    from tests.io_files import write_ply_file, xyz_fields

    suffix = path.suffix
    if suffix == ".ply":
        write_ply_file(path, xyz_fields(points))
    elif suffix == ".npy":
        np.save(path, points)
    elif suffix == ".npz":
        np.savez(path, points=points)
    elif suffix == ".xyz":
        np.savetxt(path, points)
    elif suffix == ".las":
        header = laspy.LasHeader(point_format=6, version="1.4")
        header.scales = [0.001, 0.001, 0.001]
        header.offsets = [5.0e5, 4.0e6, 0.0]
        las = laspy.LasData(header)
        las.x, las.y, las.z = (points + [5.0e5, 4.0e6, 0.0]).T
        las.write(str(path))
    elif suffix == ".e57":
        with pye57.E57(str(path), mode="w") as image:
            image.write_scan_raw(
                {f"cartesian{a.upper()}": points[:, j] for j, a in enumerate("xyz")}
            )


#: (file name, coordinates, whether reading holds them as float64)
WIDTHS = [
    ("float.ply", np.float32, False),
    ("double.ply", np.float64, True),
    ("single.npy", np.float32, False),
    ("double.npy", np.float64, True),
    ("single.npz", np.float32, False),
    ("double.npz", np.float64, True),
    ("scan.xyz", np.float64, True),
    ("small.las", np.float64, False),  # float32 offsets on its 1 mm grid
    ("wide.las", np.float64, True),  # 10 km at 1 mm: more steps than float32 offsets hold
    ("scan.e57", np.float64, True),
]


@pytest.mark.parametrize("name, dtype, wide", WIDTHS, ids=[w[0] for w in WIDTHS])
def test_the_inspection_says_which_clouds_are_held_as_float64(tmp_path, name, dtype, wide):
    """What ``inspect_cloud`` tells the memory check from the header is what reading holds."""
    from mslcore import io

    rng = np.random.default_rng(0)
    points = (rng.random((500, 3)) * (1e4 if name == "wide.las" else 10.0)).astype(dtype)
    path = tmp_path / name
    _write_cloud(path, points)
    assert io.inspect_cloud(path).float64 is wide
    assert io.read_cloud(path).points.dtype == (np.float64 if wide else np.float32)


def test_float64_coordinates_need_their_bytes_more(tmp_path, monkeypatch):
    """The same count passes as float32 and is refused as float64 where the room lies between."""
    n, tile = 50_000_000, 1_000_000
    wide = memory.needed_bytes(n, tile, float64=True)
    assert wide == memory.needed_bytes(n, tile) + memory.FLOAT64_PER_POINT * n
    (tmp_path / "memory.max").write_text(str(wide - 2**20))  # room for float32, not float64
    (tmp_path / "memory.current").write_text("0")
    monkeypatch.setattr(memory, "_CGROUP", tmp_path)
    monkeypatch.setattr(memory, "_meminfo_available", lambda: None)
    memory.check_memory(n, tile, resident=0)
    with pytest.raises(InputError, match=r"50000000 points \(float64\) need") as caught:
        memory.check_memory(n, tile, resident=0, float64=True)
    assert caught.value.code == "too_large"


@pytest.mark.parametrize("kind", ["float", "double"])
def test_a_scan_this_machine_cannot_hold_is_refused_before_it_is_read(tmp_path, kind):
    available = memory.available_bytes()
    if available is None:
        pytest.skip("this system does not say how much memory is left")
    n = int(available / memory.CLOUD_PER_POINT) + 100_000_000  # needs more than is left
    path = tmp_path / "huge.ply"  # its header over a sparse file of the size it promises
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
    header += "".join(f"property {kind} {axis}\n" for axis in "xyz") + "end_header\n"
    with open(path, "wb") as stream:
        stream.write(header.encode())
        stream.truncate(len(header) + (12 if kind == "float" else 24) * n)
    run = subprocess.run(
        [sys.executable, "-m", "mslcore.cli", "detect", path, "-o", tmp_path / "o.ply"]
        + ["--max-points", str(2 * n)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr
    told = "" if kind == "float" else " (float64)"
    assert f"{n} points{told} need about" in run.stderr and "GiB is left" in run.stderr
    assert not (tmp_path / "o.ply").exists()


def test_a_job_the_worker_cannot_hold_fails_too_large_before_its_read(
    tmp_path, model_path, monkeypatch
):
    from mslcore import io
    from worker.jobs import JobRecord
    from worker.runner import JobRunner
    from worker.settings import Settings
    from worker.storage import LocalStorage

    available = memory.available_bytes()
    if available is None:
        pytest.skip("this system does not say how much memory is left")
    storage = LocalStorage(tmp_path / "data")
    upload = storage.new_upload_path()
    upload.parent.mkdir(parents=True, exist_ok=True)
    upload.write_bytes(b"not read: the count alone refuses it")
    n = int(available / memory.CLOUD_PER_POINT) + 100_000_000  # as the upload declared it
    record = JobRecord(
        id="a" * 32,
        created_at=0.0,
        n_points=n,
        input_float64=True,
        input_format="ply",
        input_filename="scan.ply",
        input_file="input.ply",
    )
    storage.create(record, upload)
    monkeypatch.setattr(io.cloud, "MAX_POINTS", io.MAX_POINTS)  # the runner raises it
    settings = Settings(data_dir=tmp_path / "data", model_path=model_path, max_points=2 * n)
    JobRunner(settings, storage).run(record.id, me="here:1")
    ended = storage.read(record.id)
    assert ended.state == "failed" and ended.error.code == "too_large", ended
    assert f"{n} points (float64) need about" in ended.error.message


def test_an_upload_records_whether_its_coordinates_are_float64(stack, tmp_path):
    """The API's inspection tells the worker's memory check how the cloud will be held."""
    from tests.io_files import write_ply_file, xyz_fields
    from worker.storage import open_storage

    points = np.random.default_rng(3).random((3000, 3)) * [1.0, 1.0, 0.01]
    recorded = {}
    for dtype in (np.float32, np.float64):
        path = tmp_path / f"{np.dtype(dtype).name}.ply"
        write_ply_file(path, xyz_fields(points.astype(dtype)))
        files = {"file": (path.name, path.read_bytes())}
        response = stack.client.post("/v1/jobs", files=files)
        assert response.status_code == 202, response.text
        job_id = response.json()["id"]
        recorded[dtype] = open_storage(stack.settings).read(job_id).input_float64
        stack.client.delete(f"/v1/jobs/{job_id}")
    assert recorded == {np.float32: False, np.float64: True}


def test_a_tile_whose_region_does_not_fit_is_refused_before_it_is_described(tmp_path, monkeypatch):
    """Each tile checks its region (core and halo, a halo grown wide on a noisy scan) against the
    memory left, so a worker short of it fails the job too_large rather than being killed."""
    from mslcore import DetectConfig, detect

    (tmp_path / "memory.max").write_text("1000")
    (tmp_path / "memory.current").write_text("1000")  # a container with no room left
    monkeypatch.setattr(memory, "_CGROUP", tmp_path)
    monkeypatch.setattr(memory, "_resident_bytes", lambda: 0)
    points = np.random.default_rng(5).random((6000, 3)) * [1.0, 1.0, 0.01]
    assert detect(points).n_points == 6000  # described whole: no tile asks
    with pytest.raises(InputError, match=r"tile 0's \d+ points \(\d+ its own, \d+ of its halo\)"):
        detect(points, config=DetectConfig(tile_points=2000))


def test_a_noisy_cloud_whose_coarser_copy_does_not_fit_is_refused_naming_the_way_out(
    tmp_path, monkeypatch
):
    """Seeing a noisy cloud coarser outlier-tests and simplifies it whole, more memory a point
    than its tiles were checked for: asked again, and refused with what to do instead."""
    from mslcore import DetectConfig, detect
    from tests.service_fixtures import noisy_cube

    (tmp_path / "memory.max").write_text("1000")
    (tmp_path / "memory.current").write_text("1000")  # a container with no room left
    monkeypatch.setattr(memory, "_CGROUP", tmp_path)
    monkeypatch.setattr(memory, "_resident_bytes", lambda: 0)
    points, _ = noisy_cube(40_000, noise=1.5)
    with pytest.raises(InputError, match="times coarser for their noise") as refused:
        detect(points)
    assert refused.value.code == "too_large" and "--no-coarsen-noisy" in str(refused.value)
    assert detect(points, config=DetectConfig(coarsen_noisy=False)).n_points == 40_000
