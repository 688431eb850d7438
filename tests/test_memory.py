"""A cloud beyond the memory left is refused with one line before it is read, not killed by the
kernel: the estimate stays under every measured peak, the cgroup files of containers are read,
and the command line refuses a scan this machine cannot hold."""

from __future__ import annotations

import subprocess
import sys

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
#: PLY out) peak higher: the bound, with the copies' maps where there are copies, stays under
#: them too; (points, tile points, copies, peak RSS in MiB)
MEASURED_LAZ_AND_FLOAT64 = [
    (20_000_000, 1_000_000, True, 2_542),
    (300_000_000, 1_000_000, True, 18_078),
    (20_000_000, 1_000_000, False, 3_408),
]


@pytest.mark.parametrize("n, tile, peak_mib", MEASURED)
def test_the_need_is_below_every_measured_peak(n, tile, peak_mib):
    assert 0.75 * peak_mib < memory.needed_bytes(n, tile) / 2**20 < peak_mib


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
    import numpy as np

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
    with pytest.raises(InputError, match=r"3100 points \(some of them exact copies\) need") as no:
        detect(np.vstack([points, points[:100]]))
    assert no.value.code == "too_large"


def test_a_scan_this_machine_cannot_hold_is_refused_before_it_is_read(tmp_path):
    available = memory.available_bytes()
    if available is None:
        pytest.skip("this system does not say how much memory is left")
    n = int(available / memory.CLOUD_PER_POINT) + 100_000_000  # needs more than is left
    path = tmp_path / "huge.ply"  # its header over a sparse file of the size it promises
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
    header += "property float x\nproperty float y\nproperty float z\nend_header\n"
    with open(path, "wb") as stream:
        stream.write(header.encode())
        stream.truncate(len(header) + 12 * n)
    run = subprocess.run(
        [sys.executable, "-m", "mslcore.cli", "detect", path, "-o", tmp_path / "o.ply"]
        + ["--max-points", str(2 * n)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr
    assert f"{n} points need about" in run.stderr and "GiB is left" in run.stderr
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
    assert f"{n} points need about" in ended.error.message
