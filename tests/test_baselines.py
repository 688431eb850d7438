"""PCA surface variation, CGAL VCM, threshold calibration and the real-data readers."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mslcore.evaluation import baselines, datasets


def _cube_surface(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random points on the unit cube's surface and whether each lies within 0.04 of an edge."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.5, 0.5, (n, 3))
    axis = rng.integers(0, 3, n)
    points[np.arange(n), axis] = np.where(rng.uniform(size=n) < 0.5, -0.5, 0.5)
    near_edge = (np.abs(points) > 0.5 - 0.04).sum(axis=1) >= 2
    return points, near_edge


def test_surface_variation_is_zero_on_a_plane_and_bounded():
    rng = np.random.default_rng(1)
    plane = np.column_stack([rng.uniform(size=(2000, 2)), np.zeros(2000)])
    assert np.abs(baselines.surface_variation(plane, k=16)).max() < 1e-12
    blob = rng.normal(size=(2000, 3))
    sv = baselines.surface_variation(blob, k=16)
    assert sv.min() >= 0 and sv.max() <= 1 / 3 + 1e-12


def test_surface_variation_separates_cube_edges_and_is_similarity_invariant():
    points, near_edge = _cube_surface(8000)
    sv = baselines.surface_variation(points, k=16)
    assert np.median(sv[near_edge]) > 10 * np.median(sv[~near_edge])
    moved = 3.7 * Rotation.from_euler("xyz", [0.3, 1.1, -0.4]).apply(points) + 5.0
    np.testing.assert_allclose(baselines.surface_variation(moved, k=16), sv, atol=1e-9)


def test_surface_variation_chunks_agree():
    points, _ = _cube_surface(3000)
    np.testing.assert_allclose(
        baselines.surface_variation(points, k=12, chunk=257),
        baselines.surface_variation(points, k=12),
        atol=1e-12,
    )


def test_surface_variation_rejects_bad_input():
    with pytest.raises(ValueError, match="k must be"):
        baselines.surface_variation(np.zeros((50, 3)), k=3)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        baselines.surface_variation(np.zeros((50, 2)))


def test_nominal_spacing_matches_sqrt_area_over_n():
    rng = np.random.default_rng(2)
    n = 20_000
    plane = np.column_stack([rng.uniform(size=(n, 2)) * [2.0, 0.5], np.zeros(n)])  # area 1
    h = baselines.nominal_spacing(plane)
    assert h == pytest.approx(np.sqrt(1.0 / n), rel=0.2)
    grid = np.stack(np.meshgrid(np.arange(150), np.arange(150), [0.0]), -1).reshape(-1, 3) * 0.01
    assert baselines.nominal_spacing(grid) == pytest.approx(0.01, rel=0.2)


def test_best_threshold_finds_the_separating_score():
    labels = [np.array([0, 0, 0, 1, 1], bool), np.array([0, 0, 1, 0, 0, 0], bool)]
    scores = [np.array([0.1, 0.2, 0.3, 0.8, 0.9]), np.array([0.0, 0.1, 0.7, 0.2, 0.3, 0.1])]
    threshold, f1 = baselines.best_threshold(scores, labels)
    assert f1 == pytest.approx(1.0)
    assert 0.3 < threshold <= 0.7
    # an edge-free cloud where nothing is found has no F1 (metrics.f1_score's rule): the mean
    # is over the clouds with edges, not lifted by "perfect" empty ones
    from mslcore.evaluation.metrics import f1_score

    scores.append(np.array([0.9, 0.2, 0.8, 0.1]))
    labels.append(np.array([1, 1, 0, 0], bool))
    flat = [np.zeros(40, bool)] * 2
    low = [np.full(40, 0.05)] * 2
    threshold, f1 = baselines.best_threshold(scores + low, labels + flat)
    expected = np.mean([f1_score(y, s >= threshold) for s, y in zip(scores, labels)])
    assert f1 == pytest.approx(expected) and f1 < 1.0


def test_calibrate_prefers_the_parameter_that_separates():
    points, near_edge = _cube_surface(4000)
    clouds = [(points, near_edge)]

    def score(p, noise_scale):  # the truth plus noise of a given size
        rng = np.random.default_rng(0)
        return near_edge + noise_scale * rng.normal(size=len(p))

    cal = baselines.calibrate(score, [2.0, 0.01], clouds)
    assert cal.parameter == 0.01 and cal.f1 > 0.99 and cal.n_clouds == 1
    with pytest.raises(ValueError):
        baselines.calibrate(score, [1.0], [])


def _vcm_tool():
    try:
        return baselines.build_vcm_tool()
    except RuntimeError as exc:
        pytest.skip(f"VCM tool not buildable here: {exc}")


def test_vcm_ratio_matches_cgal_feature_edge_test(tmp_path):
    tool = _vcm_tool()
    points, near_edge = _cube_surface(4000)
    h = baselines.nominal_spacing(points)
    src, cov_file, flags_file = tmp_path / "p.bin", tmp_path / "c.bin", tmp_path / "f.bin"
    points.astype("<f8").tofile(src)
    threshold = 0.12
    subprocess.run(
        [
            str(tool),
            str(src),
            str(cov_file),
            str(6 * h),
            str(3 * h),
            str(threshold),
            str(flags_file),
        ],
        check=True,
    )
    flags = np.fromfile(flags_file, dtype=np.uint8).astype(bool)
    ratio = baselines.vcm_ratio(np.fromfile(cov_file, dtype="<f8").reshape(-1, 6))
    decided = np.abs(ratio - threshold) > 1e-9
    np.testing.assert_array_equal(flags[decided], ratio[decided] >= threshold)
    scores = baselines.vcm_scores(points, radius=3.0, tool=tool)
    np.testing.assert_allclose(scores, ratio, atol=1e-9)
    assert np.median(scores[near_edge]) > 3 * np.median(scores[~near_edge])


def test_vcm_ratio_of_known_covariances():
    # diag(1, 2, 3) in CGAL's layout (xx xy xz yy yz zz): middle / sum = 2 / 6
    cov = np.array([[1.0, 0, 0, 2.0, 0, 3.0], [np.nan, 0, 0, 1, 0, 1]])
    np.testing.assert_allclose(baselines.vcm_ratio(cov), [2 / 6, 0.0])


def test_vcm_rejects_bad_radii():
    with pytest.raises(ValueError, match="radii"):
        baselines.vcm_covariances(
            np.random.default_rng(0).normal(size=(100, 3)),
            offset_radius=0,
            convolution_radius=1,
            tool="/nonexistent",
        )


needs_data = pytest.mark.skipif(
    not datasets.data_root().is_dir(), reason="shared data folder not present"
)


@needs_data
def test_pcednet_reader_aligns_labels_points_and_peers():
    cloud = next(datasets.real_set("pced-abc"))
    n = len(cloud.points)
    assert cloud.points.shape == (n, 3) and cloud.labels.shape == (n,)
    assert np.linalg.norm(np.ptp(cloud.points, axis=0)) == pytest.approx(1.0)
    assert 0.02 < cloud.labels.mean() < 0.15
    assert {"ecnet", "pcpnetabc", "pced", "CA"} <= set(cloud.peers)
    assert all(v.shape == (n,) and set(np.unique(v)) <= {0.0, 1.0} for v in cloud.peers.values())
    # PCPNet's stored output uses the second colour only: it must not come out empty
    assert cloud.peers["PCPNet"].any()


@needs_data
def test_other_real_readers():
    (abc,) = datasets.real_set("abc00005")
    assert len(abc.points) == 16_332 and abc.labels.sum() == 970
    pienet = list(datasets.real_set("pienet1024", limit=3))
    assert all(c.points.shape == (1024, 3) and 0 <= c.peers["pienet"].min() for c in pienet)
    (clean,), (noisy,) = datasets.real_set("fandisk"), datasets.real_set("fandisk-noisy")
    np.testing.assert_array_equal(clean.labels, noisy.labels)
    assert 0.05 < clean.labels.mean() < 0.35 and not np.allclose(clean.points, noisy.points)
    with pytest.raises(ValueError, match="unknown real set"):
        next(datasets.real_set("nope"))


@needs_data
def test_stored_peers_scored_by_our_metrics_reproduce_the_authors_table():
    """SHREC model 01: our cloud_metrics on the stored predictions give the PCEDNet site's row."""
    from mslcore.evaluation.metrics import cloud_metrics

    cloud = next(datasets.real_set("pced-shrec"))
    assert cloud.name == "shrec/01"
    tables = datasets.data_root() / "pcednet_supp" / "paper_metric_tables" / "shrec"
    for peer, table in (("pced", "pced.txt"), ("ecnet", "ecnet.txt"), ("CA", "ca.txt")):
        precision, recall, mcc = np.loadtxt(tables / table, comments="#")[0, :3]
        m = cloud_metrics(cloud.points, cloud.labels, cloud.peers[peer], 0.5)
        assert (m["precision"], m["recall"], m["MCC"]) == pytest.approx(
            (precision, recall, mcc), abs=1e-5
        )
