"""LAS/LAZ coordinates held as float32 offsets on the file's grid (``LocalFrame``): 12 bytes a
point rather than 24, every output giving the file's own coordinates back, bit for bit, and the
detection and curves of the cloud the same as of its coordinates in float64. A file whose
records span too many grid steps for float32, or whose header's bounds are wrong, is read as
float64 as before."""

from __future__ import annotations

import struct

import laspy
import numpy as np
import pytest

from mslcore import io, trace_curves
from mslcore.evaluation.curve_eval import curve_metrics
from mslcore.io.cloud import LocalFrame
from mslcore.pipeline import detect, detect_file
from mslcore.training.synthetic import TEST_SETS, make_cloud
from tests.io_files import geo_points, make_detection, write_las_file

#: where LAS 1.2-1.4 headers hold the bounds: max x, min x, max y, min y, max z, min z (doubles)
BOUNDS_OFFSET = 179


def _file_xyz(path) -> np.ndarray:
    las = laspy.read(str(path))
    return np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])


@pytest.mark.parametrize("suffix", ["las", "laz"])
def test_las_coordinates_are_float32_offsets_and_every_output_gives_the_file_values(
    tmp_path, suffix
):
    write_las_file(tmp_path / f"in.{suffix}", geo_points(), point_format=7, version="1.4")
    cloud = io.read_cloud(tmp_path / f"in.{suffix}")
    exact = _file_xyz(tmp_path / f"in.{suffix}")
    assert cloud.points.dtype == np.float32 and isinstance(cloud.frame, LocalFrame)
    assert np.abs(cloud.points).max() < 60  # centred: no bits spent on (5e5, 4e6)
    np.testing.assert_array_equal(cloud.coordinates(), exact)  # bit for bit
    np.testing.assert_allclose(cloud.points + cloud.origin, exact, atol=2.5e-4)

    detection = make_detection(cloud.points)
    io.write_detection(tmp_path / "out.ply", cloud, detection)
    io.write_detection(tmp_path / "out.npz", cloud, detection)
    io.write_detection(tmp_path / "out.las", cloud, detection)
    ply = io.read_cloud(tmp_path / "out.ply")
    assert ply.points.dtype == np.float64
    np.testing.assert_array_equal(ply.points, exact)
    with np.load(tmp_path / "out.npz") as saved:
        np.testing.assert_array_equal(saved["points"], exact)
    np.testing.assert_array_equal(_file_xyz(tmp_path / "out.las"), exact)


def test_a_las_spanning_more_grid_steps_than_float32_holds_is_read_as_float64(tmp_path):
    points = geo_points()
    points[0, 0] += 2 * LocalFrame.MAX_STEPS * 0.001  # 8.4 km further at a 1 mm scale
    write_las_file(tmp_path / "wide.las", points)
    cloud = io.read_cloud(tmp_path / "wide.las")
    assert cloud.frame is None and cloud.points.dtype == np.float64
    np.testing.assert_array_equal(cloud.points, _file_xyz(tmp_path / "wide.las"))


def test_a_las_whose_header_bounds_are_wrong_is_read_as_float64(tmp_path):
    """Bounds that hold no record (a writer that left them 0): the first record beyond what
    the planned frame holds makes the reader start again in float64, nothing lost."""
    write_las_file(tmp_path / "c.las", geo_points(), point_format=6, version="1.4")
    data = bytearray((tmp_path / "c.las").read_bytes())
    data[BOUNDS_OFFSET : BOUNDS_OFFSET + 48] = struct.pack("<6d", 0, 0, 0, 0, 0, 0)
    (tmp_path / "c.las").write_bytes(bytes(data))
    cloud = io.read_cloud(tmp_path / "c.las")
    assert cloud.frame is None and cloud.points.dtype == np.float64
    np.testing.assert_array_equal(cloud.points, _file_xyz(tmp_path / "c.las"))


@pytest.fixture(scope="module")
def georeferenced_part(tmp_path_factory):
    """A generated 10k-point part, 10 times its size, at (5e5, 4e6, 100) in a 0.1 mm LAS."""
    part = make_cloud(TEST_SETS["clean"]["seeds"][5], n_points=10_000)
    shift, size, scale = np.array([5.0e5, 4.0e6, 100.0]), 10.0, 1e-4
    path = tmp_path_factory.mktemp("geo") / "part.las"
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = [scale] * 3, shift
    las = laspy.LasData(header)
    las.x, las.y, las.z = (part.points * size + shift).T
    las.write(str(path))
    return path, part, shift, size


def test_a_georeferenced_part_is_answered_as_its_float64_coordinates(georeferenced_part, tmp_path):
    """As well as the file's coordinates in float64 are (the labels of points at the threshold
    move with the last bits of any coordinates: a float64 translation alone moves 0.45 % of
    them), with curves in the file's coordinates, on the part's true edges."""
    path, part, shift, size = georeferenced_part
    result = detect_file(path, tmp_path / "out.ply")
    assert result.origin is not None
    reference = detect(_file_xyz(path))
    assert reference.origin is None
    assert np.mean(result.labels == reference.labels) > 0.99
    assert abs(_f1(result.labels, part.labels) - _f1(reference.labels, part.labels)) < 0.01

    curves = trace_curves(result.points, result)
    segments = part.sharp_segments * size + shift
    scores = curve_metrics(curves, segments, part.spacing * size)
    assert scores["accuracy_h"] < 0.6 and scores["completeness"] > 0.7, scores
    np.testing.assert_array_equal(io.read_cloud(tmp_path / "out.ply").points, _file_xyz(path))


def _f1(labels: np.ndarray, truth: np.ndarray) -> float:
    return 2 * np.sum(labels & truth) / (labels.sum() + truth.sum())


def test_a_job_of_a_georeferenced_las_gives_its_view_and_curves_in_the_file_coordinates(
    georeferenced_part, tmp_path
):
    """The worker's whole-cloud run: the dashboard's view (a sample of the points) and the
    curves lie where the file's points do, not at its offsets."""
    import warnings

    from tests.service_fixtures import wired_app
    from worker.runner import JobRunner
    from worker.settings import Settings
    from worker.storage import LocalStorage

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    path, part, shift, size = georeferenced_part
    settings = Settings(
        data_dir=tmp_path / "app",
        broker_url="filesystem://",
        housekeeping_interval=3600,
        view_points=2_000,  # a view is drawn of this 10k-point job
    )
    storage = LocalStorage(tmp_path / "data")
    with TestClient(wired_app(settings, storage)) as client:
        files = {"file": ("part.las", path.read_bytes())}
        job = client.post("/v1/jobs", files=files, data={"curves": "true"}).json()
        JobRunner(settings, storage).run(job["id"], me="here:1")
        view = client.get(f"/v1/jobs/{job['id']}/view")
        curves = client.get(f"/v1/jobs/{job['id']}/curves").json()
    assert view.status_code == 200, view.text
    (tmp_path / "view.ply").write_bytes(view.content)
    shown = io.read_cloud(tmp_path / "view.ply")
    rows = np.asarray(shown.properties["index"])
    assert len(rows) == 2_000
    np.testing.assert_array_equal(shown.points, _file_xyz(path)[rows])
    corners = np.asarray(curves["corners"])
    low, high = shift + part.points.min(axis=0) * size, shift + part.points.max(axis=0) * size
    assert len(curves["curves"]) > 5 and len(corners) > 0
    assert ((corners > low - 0.1) & (corners < high + 0.1)).all()
