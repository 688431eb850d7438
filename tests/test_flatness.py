"""Flat points skip the network (``mslcore.flatness``): which points are flat, and that
skipping them changes no label."""

import numpy as np
import pytest

from mslcore import DetectConfig, detect
from mslcore.features import compute_features
from mslcore.flatness import flat_rows
from mslcore.scoring import scored_rows
from mslcore.training.synthetic import TEST_SETS, make_cloud


def _flat(points):
    """Per input point, whether it is flat, from the features ``detect`` computes."""
    features = compute_features(points, config=DetectConfig())
    rows = flat_rows(
        features.neighbour_data, features.largest, unit=features.unit, n_rows=features.n_core
    )
    flat = np.empty(len(points), dtype=bool)
    flat[features.order] = rows
    return flat


def _jittered_grid(n_side, rng):
    u, v = np.meshgrid(np.arange(n_side, dtype=float), np.arange(n_side, dtype=float))
    uv = np.stack([u.ravel(), v.ravel()], axis=1) + rng.uniform(-0.3, 0.3, (n_side**2, 2))
    return uv / n_side


def test_the_inside_of_a_plane_is_flat_and_its_border_is_not():
    uv = _jittered_grid(120, np.random.default_rng(0))
    points = np.column_stack([uv, np.zeros(len(uv))]) @ np.linalg.qr(np.ones((3, 3)) + np.eye(3))[0]
    flat = _flat(points)
    from_border = np.minimum(uv, 1 - uv).min(axis=1) * 120  # in grid steps (~h)
    assert flat[from_border > 12].mean() > 0.99  # DIN's random thinning moves a centroid a little
    assert not flat[from_border < 1.5].any()  # a hole's or a scan's border may be an edge


def test_points_near_a_fold_are_not_flat_and_far_from_it_are():
    rng = np.random.default_rng(1)
    uv = _jittered_grid(140, rng)
    x, y = uv[:, 0] - 0.5, uv[:, 1]
    angle = np.radians(30)  # a fold of 30 deg, the BENCHMARK rule's smallest sharp edge
    z = np.where(x > 0, x * np.tan(angle), 0.0)
    flat = _flat(np.column_stack([x, y, z]))
    steps = np.abs(x) * 140
    inside = (y * 140 > 15) & (y * 140 < 125)
    assert not flat[inside & (steps < 3)].any()
    far = (x < 0) & (steps > 20) & (steps < 70 - 12)  # clear of the fold and of the border
    assert flat[inside & far].mean() > 0.99


def test_the_inside_of_a_cylinder_is_flat():
    uv = _jittered_grid(120, np.random.default_rng(2))
    radius = 25 / 120  # 25 spacings: a neighbourhood spans 30 degrees of it
    angle = uv[:, 0] / radius
    points = np.column_stack([radius * np.cos(angle), radius * np.sin(angle), uv[:, 1]])
    flat = _flat(points)
    from_border = np.minimum(uv, 1 - uv).min(axis=1) * 120
    assert flat[from_border > 12].mean() > 0.99


@pytest.fixture(scope="module")
def part():
    return make_cloud(TEST_SETS["clean"]["seeds"][5], n_points=30_000)


def test_skipping_flat_points_changes_no_label_and_no_other_probability(part):
    skipped = detect(part.points, config=DetectConfig(skip_flat=True))
    every = detect(part.points, config=DetectConfig(skip_flat=False))
    flat = _flat(part.points)
    assert 0.1 < flat.mean() < 0.9, flat.mean()  # the test can see a difference
    assert (skipped.sharpness[flat] == 0).all()
    assert (every.sharpness[flat] < 0.5 * every.threshold).all()
    np.testing.assert_allclose(skipped.sharpness[~flat], every.sharpness[~flat], atol=1e-6)
    np.testing.assert_array_equal(skipped.labels, every.labels)


def test_descriptors_of_chosen_rows_are_those_rows_of_a_slice(part):
    features = compute_features(part.points[:8_000], config=DetectConfig())
    rows = scored_rows(features)
    assert 0 < len(rows) < features.n_core
    chosen = rows[rows < 3_000]
    whole = features.describe(slice(0, 3_000))
    # equal up to rounding: once the network has run in this process, two calls can differ in
    # a row's last bits (seen on near-zero eigenvalue ratios)
    np.testing.assert_allclose(features.describe(chosen), whole[chosen], rtol=1e-4, atol=1e-7)
    with pytest.raises(ValueError, match="core rows"):
        features.describe(np.array([features.n_core]))
