"""Stray points are flagged (``mslcore.outliers``), never labelled sharp, and leave every other
point's answer exactly as it is without them."""

from __future__ import annotations

import numpy as np
import pytest

from mslcore.config import DetectConfig
from mslcore.outliers import find_outliers
from tests.service_fixtures import cube_points, generated_part, with_strays

RATIO = DetectConfig().outlier_ratio


@pytest.fixture(scope="module")
def part():
    return generated_part(12_000, seed=11).astype(np.float64)


@pytest.fixture(scope="module")
def scanned(part):
    return with_strays(part, 60, seed=5)


def test_stray_points_are_found_and_surface_points_are_not(scanned):
    cloud, stray = scanned
    flagged = find_outliers(cloud, ratio=RATIO)
    assert (flagged & stray).sum() >= 0.9 * stray.sum()
    assert (flagged & ~stray).sum() <= 0.0005 * (~stray).sum()


@pytest.mark.parametrize(("step", "most"), [(4, 0.0003), (10, 0.002)])
def test_density_that_varies_is_not_read_as_outliers(step, most):
    # one face sampled `step` times more densely than the others (two scans overlap there, or
    # the sensor was closer): each side of the step is judged at its own spacing
    points = cube_points(40_000, seed=2)
    sparse = points[:, 0] > -0.5
    keep = ~sparse | (np.random.default_rng(0).uniform(size=len(points)) < 1 / step)
    assert find_outliers(points[keep], ratio=RATIO).mean() <= most


def test_the_answer_does_not_depend_on_threads_and_tiny_clouds_have_none(scanned):
    cloud, _ = scanned
    assert np.array_equal(
        find_outliers(cloud, ratio=RATIO, workers=1), find_outliers(cloud, ratio=RATIO, workers=2)
    )
    assert not find_outliers(cloud[:30], ratio=RATIO).any()


def test_a_fog_of_strays_is_flagged_and_a_far_sparse_wall_is_not(part):
    """300 strays filling a box twice the part's size, three sizes off it, each nearer other
    strays than the part (and its 10th neighbour some 14 times as far as the part's points'):
    to the spacing tests they read as a sparse surface. A wall of 300 points, as far off on the
    other side, is a sparse surface, and stays."""
    rng = np.random.default_rng(8)
    size = float(np.ptp(part, axis=0).max())
    centre = part.mean(axis=0)
    fog = centre + [3 * size, 0, 0] + (rng.random((300, 3)) - 0.5) * 2 * size
    wall = (rng.random((300, 2)) - 0.5) * 2 * size
    wall = centre + np.column_stack([np.full(300, -3 * size), wall])
    cloud = np.vstack([part, fog, wall])
    flagged = find_outliers(cloud, ratio=RATIO)
    n = len(part)
    assert not flagged[:n].any()
    assert flagged[n : n + 300].mean() >= 0.9
    assert flagged[n + 300 :].mean() <= 0.05


def test_the_features_knn_gives_the_same_flags(scanned):
    # detect reads the test's neighbours from the k-NN its features query anyway
    from mslcore.graph import knn_query
    from mslcore.outliers import OUTLIER_CONTEXT, outliers_from_knn

    cloud, _ = scanned
    order = np.random.default_rng(3).permutation(len(cloud))
    shuffled = cloud[order] - cloud.mean(axis=0)
    flags = outliers_from_knn(shuffled, *knn_query(shuffled, OUTLIER_CONTEXT + 1), ratio=RATIO)
    expected = find_outliers(cloud, ratio=RATIO)
    assert expected.any()
    np.testing.assert_array_equal(flags, expected[order])
    assert not outliers_from_knn(cloud[:30], *knn_query(cloud[:30], 30), ratio=RATIO).any()
    with pytest.raises(ValueError, match="need"):
        outliers_from_knn(cloud, *knn_query(cloud, 20), ratio=RATIO)


@pytest.mark.parametrize(
    "options",
    [{"ratio": 1.0}, {"ratio": RATIO, "k": 0}, {"ratio": RATIO, "k": 40, "context": 32}],
    ids=str,
)
def test_bad_options_are_refused(options, part):
    with pytest.raises(ValueError):
        find_outliers(part, **options)


def test_detect_leaves_outliers_out_and_every_other_answer_unchanged(part):
    from mslcore import DetectConfig, detect

    cloud, stray = with_strays(part, 60, seed=5, gap=8.0)
    clean = detect(part)
    with_stray = detect(cloud)
    assert with_stray.n_points == len(cloud)
    outliers = with_stray.outliers
    assert (outliers & stray).sum() >= 0.9 * stray.sum() and not (outliers & ~stray).any()
    assert not with_stray.labels[outliers].any()
    assert (with_stray.sharpness[outliers] == 0).all()
    assert (with_stray.normals[outliers] == 0).all()
    # stray points never reached a neighbourhood: the surface's answers are those without them
    surface = ~stray
    assert (outliers == stray).all()  # each 8 spacings or more off the part
    np.testing.assert_array_equal(with_stray.labels[surface], clean.labels)
    np.testing.assert_array_equal(with_stray.sharpness[surface], clean.sharpness)
    kept_all = detect(cloud, config=DetectConfig(outlier_ratio=None))
    assert kept_all.outliers is None and kept_all.n_outliers == 0


def test_tiles_flag_their_own_outliers_as_the_whole_cloud_does(scanned):
    """Each tile tests its own points, with the levels the survey froze, and its halo holds
    what the flags within its core's reach read."""
    from mslcore import DetectConfig, detect

    cloud, stray = scanned
    whole = detect(cloud)
    tiled = detect(cloud, config=DetectConfig(tile_points=1_500))
    assert tiled.tiles >= 8
    np.testing.assert_array_equal(tiled.outliers, whole.outliers)
    assert (tiled.outliers & stray).sum() >= 0.9 * stray.sum()
    assert not tiled.labels[tiled.outliers].any()
    assert (tiled.labels == whole.labels).mean() >= 0.999


def test_the_answers_follow_the_points_not_their_rows(scanned):
    """A point's neighbourhoods are drawn by a hash of its coordinates: the rows shuffled,
    strays among them, every point gets the same answer."""
    from mslcore import detect

    cloud, _ = scanned
    first = detect(cloud)
    shuffle = np.random.default_rng(0).permutation(len(cloud))
    again = detect(cloud[shuffle])
    np.testing.assert_array_equal(again.outliers, first.outliers[shuffle])
    assert np.mean(again.sharpness == first.sharpness[shuffle]) >= 0.999
    assert np.mean(again.labels == first.labels[shuffle]) >= 0.999


def test_a_preview_maps_outliers_back_to_input_rows(scanned):
    from mslcore import DetectConfig, detect

    cloud, _ = scanned
    preview = detect(cloud, config=DetectConfig(target_points=4_000))
    assert not preview.outliers[preview.kept_indices].any()
    assert not preview.labels[preview.outliers].any()
