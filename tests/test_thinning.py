"""A preview of a cloud far larger than it is made of a copy by cubes (``mslcore.thinning``):
one point per cube whatever the row order or block size, every point given its nearest kept
point's answer, the outliers tested on the whole cloud (or tile by tile) first."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mslcore import DetectConfig, detect, thinning
from mslcore.outliers import find_outliers
from mslcore.thinning import THIN_RATIO, preview_copy, spread_nearest, thin_by_cubes
from tests.service_fixtures import generated_part, with_strays


def cube_reference(points: np.ndarray, side: float, seed: int) -> np.ndarray:
    """The rows ``thin_by_cubes`` keeps, by sorting: the lowest coordinate hash per cube."""
    cells = np.floor((points - points.min(axis=0).astype(np.float64)) / side).astype(np.int64)
    _, cube = np.unique(cells, axis=0, return_inverse=True)
    order = np.lexsort((thinning._coordinate_hash(points, seed), cube.ravel()))
    first = np.r_[True, np.diff(cube.ravel()[order]) != 0]
    return np.sort(order[first])


def test_one_point_per_cube_in_any_order_and_any_block_size(monkeypatch):
    points = np.random.default_rng(3).uniform(0.0, 1.0, (60_000, 3)).astype(np.float32)
    expected = cube_reference(points, 0.04, seed=5)
    assert 10_000 < len(expected) < 16_000  # most cubes hold a few points
    assert np.array_equal(thin_by_cubes(points, side=0.04, seed=5), expected)
    # blocks of 1,000 rows, and a table that starts small and doubles many times
    monkeypatch.setattr(thinning, "BLOCK_ROWS", 1_000)
    monkeypatch.setattr(thinning, "_FIRST_SLOTS", 16)
    order = np.random.default_rng(4).permutation(len(points))
    kept = thin_by_cubes(points[order], side=0.04, seed=5)
    assert np.array_equal(np.sort(order[kept]), expected)
    other_seed = thin_by_cubes(points, side=0.04, seed=6)
    assert len(other_seed) == len(expected) and not np.array_equal(other_seed, expected)


def test_rows_left_out_are_never_kept_and_bad_sides_are_refused():
    points = np.random.default_rng(0).uniform(0.0, 1.0, (20_000, 3))
    leave_out = np.zeros(len(points), dtype=bool)
    leave_out[::3] = True
    kept = thin_by_cubes(points, side=0.1, leave_out=leave_out)
    assert not leave_out[kept].any()
    assert np.array_equal(
        kept, np.flatnonzero(~leave_out)[cube_reference(points[~leave_out], 0.1, 0)]
    )
    for side in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="side must be > 0"):
            thin_by_cubes(points, side=side)


def test_the_copy_holds_a_few_times_the_preview_and_every_point_takes_its_nearest(monkeypatch):
    points = generated_part(200_000, seed=905_001)
    rows = preview_copy(points, 1_000, seed=0)
    assert 8 * 1_000 <= len(rows) <= THIN_RATIO * 1_000
    values = np.arange(len(rows)) * 3 + 1
    monkeypatch.setattr(thinning, "BLOCK_ROWS", 7_000)
    (spread,) = spread_nearest(points, points[rows], [values])
    nearest = cKDTree(points[rows].astype(np.float64)).query(points.astype(np.float64))[1]
    assert np.array_equal(spread, values[nearest])
    assert np.array_equal(spread[rows], values)  # a copy point is its own nearest


@pytest.fixture(scope="module")
def strayed():
    return with_strays(generated_part(150_000, seed=905_002), 300, seed=8)


def test_a_preview_far_smaller_than_its_cloud_flags_the_whole_clouds_strays(strayed):
    points, stray = strayed
    config = DetectConfig(target_points=4_000)
    assert len(points) > THIN_RATIO * config.target_points
    seen = detect(points, config=config)
    # the outliers are the whole cloud's, as a preview of the cloud itself flags them
    expected = find_outliers(points, ratio=config.outlier_ratio)
    assert np.array_equal(seen.outliers, expected) and seen.outliers[stray].mean() > 0.9
    assert not seen.labels[seen.outliers].any() and not seen.sharpness[seen.outliers].any()
    assert not seen.outliers[seen.kept_indices].any()
    assert abs(len(seen.kept_indices) - 4_000) < 0.15 * 4_000
    # every point answered as its nearest kept point (of the preview seen), outliers aside
    nearest = cKDTree(points[seen.kept_indices]).query(points)[1]
    inliers = ~seen.outliers
    assert np.array_equal(seen.labels[seen.kept_indices][nearest][inliers], seen.labels[inliers])
    assert np.array_equal(
        seen.sharpness[seen.kept_indices][nearest][inliers], seen.sharpness[inliers]
    )
    assert seen.labels.mean() > 0.02  # the part's edges are found
    # in tiles, each tile tests its own points: the same strays
    tiled = detect(points, config=config.with_(tile_points=40_000))
    assert (tiled.outliers != seen.outliers).mean() < 1e-3
    assert tiled.outliers[stray].mean() > 0.9
