"""Tests of the scanner simulation (mslcore.training.scan): count, determinism, stray points, noise,
labels, occlusion and misregistration."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from mslcore.training import synthetic as syn
from mslcore.training.sampling import sample_surface
from mslcore.training.scan import Scan, ScanOptions, distance_to_mesh, scan_cloud, simulate_scan

N = 4_000
SEED = 1_300_007


@pytest.fixture(scope="module")
def shape():
    return syn.make_mesh(SEED)


@pytest.fixture(scope="module")
def scan(shape) -> Scan:
    mesh, segments = shape
    return simulate_scan(mesh, segments, N, seed=SEED, options=ScanOptions(stray_fraction=0.02))


@pytest.fixture(scope="module")
def dense(shape) -> cKDTree:
    """A dense surface sample (~0.2 h apart) to measure distances to the surface."""
    points, _ = sample_surface(shape[0], 100 * N, np.random.default_rng(0))
    return cKDTree(points)


def _segment_hits(origin: np.ndarray, ends: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Whether the segment origin -> end crosses a triangle strictly before its end
    (Möller-Trumbore), per end."""
    a, e1, e2 = (
        triangles[:, 0],
        triangles[:, 1] - triangles[:, 0],
        triangles[:, 2] - triangles[:, 0],
    )
    out = np.zeros(len(ends), dtype=bool)
    for i, end in enumerate(ends):
        d = end - origin
        p = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > 1e-15
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = origin - a
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = (q @ d) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
        inside = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
        out[i] = bool((inside & (t > 1e-9) & (t < 1 - 1e-7)).any())
    return out


def test_count_determinism_and_fields(shape, scan):
    mesh, segments = shape
    cloud = scan.cloud
    assert cloud.points.shape == cloud.clean_points.shape == (N, 3)
    assert cloud.normals.shape == (N, 3) and cloud.normals.dtype == np.float32
    assert cloud.labels.shape == cloud.stray.shape == scan.view.shape == (N,)
    assert cloud.spacing == pytest.approx(np.sqrt(mesh.area / N))
    assert 3 <= len(scan.sensors) <= 5
    again = simulate_scan(mesh, segments, N, seed=SEED, options=ScanOptions(stray_fraction=0.02))
    for a, b in zip(scan.cloud, again.cloud):
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(scan.view, again.view)
    other = scan_cloud(mesh, segments, N, seed=SEED + 1)
    assert len(other.points) == N and not np.array_equal(other.points, cloud.points)
    for n in (16, 999, 5_001):
        assert len(scan_cloud(mesh, segments, n, seed=3).points) == n


def test_sensors_stand_off_the_part(scan):
    distance = np.linalg.norm(scan.sensors, axis=1)  # the part is centred on the origin
    assert ((distance > 1.5 - 0.04) & (distance < 3.0 + 0.04)).all()


def test_stray_points_are_the_share_asked_and_far_from_the_surface(shape, scan, dense):
    cloud = scan.cloud
    assert cloud.stray.sum() == round(0.02 * N)
    assert not cloud.labels[cloud.stray].any()
    np.testing.assert_array_equal(cloud.points[cloud.stray], cloud.clean_points[cloud.stray])
    assert not cloud.normals[cloud.stray].any()
    h = cloud.spacing
    far, _ = dense.query(cloud.points[cloud.stray])
    assert far.min() > 2 * h
    exact = distance_to_mesh(cloud.points[cloud.stray], shape[0].vertices[shape[0].faces])
    assert exact.min() >= 4 * h * (1 - 1e-9)
    # about half of them in small clusters: a stray neighbour within 2 cluster spreads
    stray = cloud.points[cloud.stray]
    gap, _ = cKDTree(stray).query(stray, k=2)
    clustered = gap[:, 1] <= 1.5 * h
    assert 0.35 < clustered.mean() < 0.65
    none = scan_cloud(*shape, N, seed=1, options=ScanOptions(stray_fraction=0.0))
    assert not none.stray.any()


def test_surface_points_lie_within_the_range_noise(scan, dense):
    cloud, options = scan.cloud, ScanOptions()
    surface = ~cloud.stray
    reach = np.linalg.norm(cloud.clean_points[surface][:, None] - scan.sensors[None], axis=2)
    sigma = options.range_noise[0] + options.range_noise[1] * reach.max()
    h = cloud.spacing
    moved = scan.view[surface] == scan.moved_view
    offset = np.linalg.norm(cloud.points[surface] - cloud.clean_points[surface], axis=1)
    assert offset[~moved].max() <= 5 * sigma
    assert offset[moved].max() <= 5 * sigma + 0.75 * h
    # the range noise is of the advertised size, and along the rays
    assert 0.0008 < np.median(offset[~moved]) / 0.6745 < 0.0025
    gap, _ = dense.query(cloud.points[surface])
    assert np.percentile(gap, 99) <= 5 * sigma + 0.75 * h
    # clean positions are on the mesh
    assert dense.query(cloud.clean_points[surface])[0].max() < 0.5 * h


def test_labels_are_the_benchmark_rule_on_the_clean_positions(shape, scan):
    cloud = scan.cloud
    expected = syn.sharp_labels(cloud.clean_points, shape[1], cloud.spacing)
    expected[cloud.stray] = False
    np.testing.assert_array_equal(cloud.labels, expected)
    assert 0.01 < cloud.labels.mean() < 0.5


def test_every_point_is_visible_from_its_sensor(shape, scan):
    mesh = shape[0]
    triangles = mesh.vertices[mesh.faces]
    cloud = scan.cloud
    rng = np.random.default_rng(1)
    view = 0
    mine = np.flatnonzero((scan.view == view) & ~cloud.stray)
    pick = rng.choice(mine, min(150, len(mine)), replace=False)
    sensor = scan.sensors[view]
    assert not _segment_hits(sensor, cloud.clean_points[pick], triangles).any()
    # the check has teeth: many uniform surface samples are hidden from that sensor
    others, _ = sample_surface(mesh, 150, rng)
    assert _segment_hits(sensor, others, triangles).mean() > 0.3
    # and the view's normals face its sensor
    towards = np.einsum("ij,ij->i", sensor - cloud.clean_points[mine], cloud.normals[mine])
    assert (towards > 0).all()


def test_one_view_is_misregistered_by_a_fraction_of_the_spacing(scan):
    cloud, h = scan.cloud, scan.cloud.spacing
    assert 0 <= scan.moved_view < len(scan.sensors)
    for view in range(len(scan.sensors)):
        mine = (scan.view == view) & ~cloud.stray
        shift = np.linalg.norm((cloud.points[mine] - cloud.clean_points[mine]).mean(axis=0))
        if view == scan.moved_view:
            assert 0.25 * h < shift < 0.55 * h
        else:
            assert shift < 0.06 * h
    np.testing.assert_allclose(scan.motion[3], [0, 0, 0, 1])
    rotation = scan.motion[:3, :3]
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)


def test_distance_to_mesh_is_exact_on_a_cube():
    side = 0.4
    cube = trimesh.creation.box(extents=(side, side, side))
    points = np.random.default_rng(2).uniform(-0.6, 0.6, (300, 3))
    outside = np.linalg.norm(np.maximum(np.abs(points) - side / 2, 0), axis=1)
    inside = side / 2 - np.abs(points).max(axis=1)
    expected = np.where(outside > 0, outside, inside)
    np.testing.assert_allclose(distance_to_mesh(points, cube.vertices[cube.faces]), expected)


def test_bad_input_is_refused_at_the_door(shape):
    mesh, segments = shape
    with pytest.raises(ValueError, match="n_points"):
        scan_cloud(mesh, segments, 10)
    with pytest.raises(TypeError, match="ScanOptions"):
        scan_cloud(mesh, segments, N, options={"views": (3, 5)})
    for bad in (
        {"views": (0, 2)},
        {"views": (4, 3)},
        {"distance": (0.5, 1.0)},
        {"stray_fraction": 0.7},
        {"range_noise": (-1e-3, 0.0)},
        {"cluster_offset": (2.0, 3.0)},
        {"elevation_deg": (0.0, 120.0)},
    ):
        with pytest.raises(ValueError):
            ScanOptions(**bad)


def test_scan_is_a_sampling_of_the_generator_and_a_test_set():
    assert "scan" in syn.SAMPLINGS
    spec = syn.TEST_SETS["scan"]
    assert spec["sampling"] == "scan" and spec["seeds"] == range(1_300_000, 1_300_100)
    cloud = syn.make_cloud(SEED, n_points=3_000, sampling="scan")  # in a child process
    assert cloud.name == f"shape-{SEED}-scan-n0" and cloud.stray.sum() == 15
    local = syn.sample_cloud(*syn.make_mesh(SEED), 3_000, sampling="scan", seed=SEED)
    np.testing.assert_array_equal(cloud.points, local.points)
    assert syn.sample_cloud(*syn.make_mesh(SEED), 3_000, seed=SEED).stray is None


def test_training_can_mix_in_scans_which_keep_their_own_noise():
    from mslcore.config import TrainConfig
    from mslcore.training.samples import check_samplings, training_clouds

    assert "scan" not in TrainConfig().samplings  # an option, not the default
    train = TrainConfig(samplings=("uniform", "scan"), noise_levels=(0.003,))
    uniform, scanned = training_clouds([SEED, SEED + 1], train, workers=1)
    assert uniform.stray is None and "-uniform-" in uniform.name
    assert scanned.stray is not None and "-scan-" in scanned.name
    local = syn.sample_cloud(
        *syn.make_mesh(SEED + 1), len(scanned.points), sampling="scan", seed=SEED + 1
    )
    np.testing.assert_array_equal(scanned.points, local.points)  # no noise level added
    with pytest.raises(ValueError, match="samplings"):
        check_samplings(("uniform", "poisson"))


def test_a_scan_with_no_room_for_its_strays_is_a_failed_shape(shape):
    # a ShapeError, not a bare RuntimeError: the generator then moves to the seed's next shape
    # variant instead of ending a training run
    mesh, segments = shape
    options = ScanOptions(
        stray_fraction=0.02, stray_min_distance=1_000.0, cluster_offset=(1_010.0, 1_020.0)
    )
    with pytest.raises(syn.ShapeError, match="could not place"):
        simulate_scan(mesh, segments, N, seed=SEED, options=options)
