"""Tests of the synthetic CAD data generator and the BENCHMARKS.md ground-truth rule."""

import os
import signal
import time

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from mslcore.training import synthetic as syn

SIDE = 1 / np.sqrt(3)  # a cube with bbox diagonal 1


def _cube() -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(SIDE, SIDE, SIDE))


def _segfault_on_seed_7(seed: int, variant: int) -> None:
    if seed == 7 and variant == 0:
        os.kill(os.getpid(), signal.SIGSEGV)


def _always_segfault(seed: int, variant: int) -> None:
    os.kill(os.getpid(), signal.SIGSEGV)


def _seed_3_hangs_once(seed: int, variant: int) -> None:
    if seed == 3 and variant == 0:
        time.sleep(60)


def _seed_1_always_segfaults(seed: int, variant: int) -> None:
    if seed == 1:
        os.kill(os.getpid(), signal.SIGSEGV)


def _knn_density(points: np.ndarray, k: int = 16) -> np.ndarray:
    dist, _ = cKDTree(points).query(points, k=k + 1)
    return 1.0 / dist[:, -1] ** 2


def test_cube_has_its_twelve_edges():
    segments = syn.mesh_sharp_segments(_cube())
    assert segments.shape == (12, 2, 3)
    lengths = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1)
    np.testing.assert_allclose(lengths, SIDE)


def test_cube_labels_are_exactly_the_edge_band():
    mesh = _cube()
    cloud = syn.sample_cloud(mesh, syn.mesh_sharp_segments(mesh), 20_000, seed=3)
    h = cloud.spacing
    assert h == pytest.approx(np.sqrt(6 * SIDE**2 / 20_000))
    # analytic distance to the nearest edge of an axis-aligned cube centred at 0
    gap = SIDE / 2 - np.abs(cloud.clean_points)  # (n, 3), 0 on the point's own face
    pair = np.stack(
        [
            np.hypot(gap[:, 1], gap[:, 2]),
            np.hypot(gap[:, 0], gap[:, 2]),
            np.hypot(gap[:, 0], gap[:, 1]),
        ],
        1,
    )
    expected = pair.min(axis=1) <= h
    borderline = np.abs(pair.min(axis=1) - h) < 1e-9
    np.testing.assert_array_equal(cloud.labels[~borderline], expected[~borderline])
    band = 4 * h / SIDE - 4 * (h / SIDE) ** 2  # band area / total area
    assert cloud.labels.mean() == pytest.approx(band, abs=0.006)


def test_sharp_labels_band_width_and_validation():
    segment = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    points = np.array(
        [[0.5, 0.099, 0], [0.5, 0, 0.101], [1.05, 0.0, 0.0], [1.1, 0.02, 0.0], [-0.07, 0.07, 0.0]]
    )
    np.testing.assert_array_equal(
        syn.sharp_labels(points, segment, 0.1), [True, False, True, False, True]
    )
    assert not syn.sharp_labels(points, np.zeros((0, 2, 3)), 0.1).any()
    with pytest.raises(ValueError):
        syn.sharp_labels(points[:, :2], segment, 0.1)
    with pytest.raises(ValueError):
        syn.sharp_labels(points, segment, 0.0)


@pytest.mark.parametrize(
    "mesh",
    [
        trimesh.creation.icosphere(subdivisions=5),
        trimesh.creation.torus(
            major_radius=1.0, minor_radius=0.3, major_sections=96, minor_sections=96
        ),
    ],
    ids=["sphere", "torus"],
)
def test_smooth_shapes_have_no_sharp_points(mesh):
    mesh.apply_scale(1 / np.linalg.norm(mesh.extents))
    segments = syn.mesh_sharp_segments(mesh)
    assert len(segments) == 0
    cloud = syn.sample_cloud(mesh, segments, 5_000, seed=1)
    assert not cloud.labels.any()
    # the normals are the true outward unit normals
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1, atol=1e-5)


def test_normals_are_true_face_normals_on_the_cube():
    mesh = _cube()
    cloud = syn.sample_cloud(mesh, syn.mesh_sharp_segments(mesh), 3_000, seed=2)
    on_face = np.isclose(np.abs(cloud.clean_points), SIDE / 2)
    expected = np.where(on_face, np.sign(cloud.clean_points), 0.0)
    np.testing.assert_allclose(cloud.normals, expected, atol=1e-6)
    assert cloud.normals.dtype == np.float32


def test_generated_smooth_shapes_exist_and_are_smooth():
    """Some generated shapes are smooth only (negatives on curved surfaces), and their own
    tessellation stays far below the threshold."""
    smooth = 0
    for seed in range(30):
        mesh, segments = syn.make_mesh(seed)
        if len(segments) == 0:
            smooth += 1
            assert np.degrees(mesh.face_adjacency_angles.max()) < 10
    assert 1 <= smooth <= 12


def test_the_clean_test_set_has_the_shapes_its_benchmarks_were_measured_on():
    """BENCHMARKS.md's figures hold for these parts: 1 of the first 20 clean test parts is
    edge-free. A dependency that changes what the generator builds (manifold3d 4.0 made it 7)
    would silently change every generated set."""
    seeds = syn.TEST_SETS["clean"]["seeds"][:20]
    edge_free = sum(len(syn.make_mesh(seed)[1]) == 0 for seed in seeds)
    assert edge_free <= 3, edge_free


def test_an_api_error_in_the_build_is_raised_not_redrawn(monkeypatch):
    """A degenerate draw is redrawn; a call manifold3d does not accept (an API change) is not:
    redrawing it would silently turn the generated sets into other, simpler shapes."""
    from mslcore.training import shapes

    def wrong_call(rng):
        raise TypeError("cylinder(): incompatible function arguments")

    monkeypatch.setattr(shapes, "_build", wrong_call)
    with pytest.raises(TypeError, match="incompatible"):
        shapes.make_mesh(0)


def test_meshes_are_normalised_and_watertight():
    for seed in range(10):
        mesh, segments = syn.make_mesh(seed)
        assert mesh.is_watertight
        assert np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]) == pytest.approx(1.0)
        np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0, atol=1e-9)
        assert segments.ndim == 3 and segments.shape[1:] == (2, 3)


def test_typical_sharp_fraction():
    fractions = []
    for seed in range(40):
        mesh, segments = syn.make_mesh(seed)
        fractions.append(syn.sample_cloud(mesh, segments, 20_000, seed=seed).labels.mean())
    fractions = np.array(fractions)
    assert 0.04 <= np.median(fractions) <= 0.20
    cad = fractions[fractions > 0]
    assert np.mean((cad >= 0.02) & (cad <= 0.25)) >= 0.85


def test_noise_moves_points_not_labels():
    mesh, segments = syn.make_mesh(5)
    clean = syn.sample_cloud(mesh, segments, 8_000, seed=5)
    noisy = syn.sample_cloud(mesh, segments, 8_000, seed=5, noise=0.003)
    np.testing.assert_array_equal(clean.points, clean.clean_points)
    np.testing.assert_array_equal(noisy.clean_points, clean.clean_points)
    np.testing.assert_array_equal(noisy.labels, clean.labels)
    np.testing.assert_array_equal(noisy.normals, clean.normals)
    offset = noisy.points - noisy.clean_points
    assert offset.std(axis=0) == pytest.approx([0.003] * 3, rel=0.05)
    assert clean.labels.any()


def test_nonuniform_density_varies_at_least_six_fold():
    mesh = _cube()
    segments = syn.mesh_sharp_segments(mesh)
    nonuniform = syn.sample_cloud(mesh, segments, 20_000, sampling="nonuniform", seed=4)
    uniform = syn.sample_cloud(mesh, segments, 20_000, sampling="uniform", seed=4)
    ratio = lambda c: np.divide(*np.percentile(_knn_density(c.points), [90, 10]))  # noqa: E731
    assert ratio(nonuniform) >= 6.0
    assert ratio(uniform) < 3.0
    assert len(nonuniform.points) == 20_000


def test_blue_noise_is_evenly_spaced():
    mesh, segments = syn.make_mesh(8)
    blue = syn.sample_cloud(mesh, segments, 10_000, sampling="blue", seed=8)
    uniform = syn.sample_cloud(mesh, segments, 10_000, sampling="uniform", seed=8)
    nn = lambda c: cKDTree(c.points).query(c.points, k=2)[0][:, 1] / c.spacing  # noqa: E731
    assert len(blue.points) == 10_000
    assert np.mean(nn(blue)) > 0.75 > np.mean(nn(uniform))
    assert np.percentile(nn(blue), 1) > 0.5 > np.percentile(nn(uniform), 1)


def test_determinism():
    m1, s1 = syn.make_mesh(11)
    m2, s2 = syn.make_mesh(11)
    np.testing.assert_array_equal(m1.vertices, m2.vertices)
    np.testing.assert_array_equal(s1, s2)
    for sampling in syn.SAMPLINGS:
        a = syn.sample_cloud(m1, s1, 4_000, sampling=sampling, noise=0.002, seed=3)
        b = syn.sample_cloud(m2, s2, 4_000, sampling=sampling, noise=0.002, seed=3)
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.labels, b.labels)
    c = syn.sample_cloud(m1, s1, 4_000, seed=4)
    assert not np.array_equal(a.clean_points, c.clean_points)
    other = syn.make_mesh(12)[0]
    assert other.vertices.shape != m1.vertices.shape or not np.allclose(other.vertices, m1.vertices)


def test_generate_clouds_matches_in_process_and_keeps_order():
    clouds = list(syn.generate_clouds([3, 1, 2], n_points=3_000, noise=0.0012, workers=2))
    assert [c.name for c in clouds] == [f"shape-00000{s}-uniform-n0.0012" for s in (3, 1, 2)]
    mesh, segments = syn.make_mesh(1)
    local = syn.sample_cloud(mesh, segments, 3_000, noise=0.0012, seed=1)
    np.testing.assert_array_equal(clouds[1].points, local.points)
    np.testing.assert_array_equal(clouds[1].labels, local.labels)
    assert clouds[1].points.shape == (3_000, 3) and clouds[1].points.dtype == np.float64


def test_a_crashing_child_is_survived_and_retried():
    clouds = list(
        syn.generate_clouds([5, 7, 9], n_points=2_000, workers=2, fault_hook=_segfault_on_seed_7)
    )
    assert [c.name for c in clouds] == [
        "shape-000005-uniform-n0",
        "shape-000007r1-uniform-n0",
        "shape-000009-uniform-n0",
    ]
    assert all(len(c.points) == 2_000 for c in clouds)
    with pytest.raises(syn.ShapeError):
        syn.make_cloud(1, n_points=1_000, fault_hook=_always_segfault)
    with pytest.warns(RuntimeWarning, match="seed 1"):
        kept = list(
            syn.generate_clouds(
                [1, 2],
                n_points=1_000,
                max_attempts=2,
                skip_failed=True,
                fault_hook=_seed_1_always_segfaults,
            )
        )
    assert [c.name for c in kept] == ["shape-000002-uniform-n0"]
    assert syn.make_cloud(7, n_points=1_000, fault_hook=_segfault_on_seed_7).name.startswith(
        "shape-000007r1"
    )


def test_test_sets_are_fixed_and_disjoint_from_training():
    assert set(syn.TEST_SETS) == {
        "clean",
        "noise012",
        "noise020",
        "noise030",
        "sparse",
        "nonuniform",
        "scan",
    }
    training = set(syn.TRAINING_SEEDS)
    validation = set(syn.VALIDATION_SEEDS)
    assert not training & validation
    for name, spec in syn.TEST_SETS.items():
        seeds = set(spec["seeds"])
        assert seeds and not seeds & training and not seeds & validation, name
        assert spec["sampling"] in syn.SAMPLINGS
    own = ["clean", "sparse", "nonuniform", "scan"]
    for i, a in enumerate(own):
        for b in own[i + 1 :]:
            assert not set(syn.TEST_SETS[a]["seeds"]) & set(syn.TEST_SETS[b]["seeds"])
    # the noisy sets are the clean set plus noise
    for name, level in [("noise012", 0.0012), ("noise020", 0.002), ("noise030", 0.003)]:
        assert syn.TEST_SETS[name]["seeds"] == syn.TEST_SETS["clean"]["seeds"]
        assert syn.TEST_SETS[name]["noise"] == level


def test_test_set_clouds():
    sparse = list(syn.test_set("sparse", n_shapes=2))
    assert len(sparse) == 2 and all(5_000 <= len(c.points) <= 10_000 for c in sparse)
    assert len({c.name for c in sparse}) == 2
    clean = next(syn.test_set("clean", n_shapes=1))
    noisy = next(syn.test_set("noise030", n_shapes=1))
    np.testing.assert_array_equal(clean.clean_points, noisy.clean_points)
    np.testing.assert_array_equal(clean.labels, noisy.labels)
    assert clean.name != noisy.name
    with pytest.raises(ValueError):
        next(syn.test_set("nope"))


@pytest.mark.parametrize("seed", range(3))
def test_sharp_labels_match_brute_force_distance(seed):
    rng = np.random.default_rng(seed)
    segments = rng.uniform(-0.5, 0.5, (40, 2, 3))
    points = rng.uniform(-0.5, 0.5, (3_000, 3))
    spacing = 0.03
    a, ab = segments[:, 0], segments[:, 1] - segments[:, 0]
    u = np.clip(
        np.einsum("nkd,kd->nk", points[:, None] - a, ab) / np.einsum("kd,kd->k", ab, ab), 0, 1
    )
    dist = np.linalg.norm(points[:, None] - (a + u[..., None] * ab), axis=2).min(axis=1)
    labels = syn.sharp_labels(points, segments, spacing)
    clear = np.abs(dist - spacing) > 1e-3 * spacing
    np.testing.assert_array_equal(labels[clear], dist[clear] <= spacing)
    assert 0.05 < labels.mean() < 0.95


def test_bad_arguments_are_rejected():
    mesh = _cube()
    with pytest.raises(ValueError):
        syn.sample_cloud(mesh, np.zeros((0, 2, 3)), 100, sampling="poisson")
    with pytest.raises(ValueError):
        syn.sample_cloud(mesh, np.zeros((0, 2, 3)), 100, noise=-1.0)
    with pytest.raises(ValueError):
        next(syn.generate_clouds([1], sampling="poisson"))


def test_a_hung_child_is_killed_and_retried():
    start = time.monotonic()
    clouds = list(
        syn.generate_clouds(
            [2, 3], n_points=1_000, workers=2, timeout_s=4, fault_hook=_seed_3_hangs_once
        )
    )
    assert [c.name for c in clouds] == ["shape-000002-uniform-n0", "shape-000003r1-uniform-n0"]
    assert time.monotonic() - start < 30
