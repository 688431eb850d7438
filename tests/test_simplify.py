"""Isotropic simplification: uniform spacing, never upsampling, every point has its representative."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mslcore.errors import InputError
from mslcore.simplify import Simplification, simplify


def graded_plane(n: int, seed: int = 0) -> np.ndarray:
    """Unit square in z=0 whose density grows 6x from x=0 to x=1 (pdf proportional to 1+5x)."""
    rng = np.random.default_rng(seed)
    x = (np.sqrt(1.0 + 35.0 * rng.random(n)) - 1.0) / 5.0  # inverse CDF of (1+5x)/3.5
    return np.column_stack([x, rng.random(n), np.zeros(n)])


def graded_sphere(n: int, seed: int = 0) -> np.ndarray:
    """Unit sphere: uniform on the x<0 half, 6x denser on the x>0 half."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(3 * n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    keep = (p[:, 0] > 0) | (rng.random(len(p)) < 1 / 6)
    return p[keep][:n]


def nearest_neighbour_cv(points: np.ndarray) -> float:
    distances, _ = cKDTree(points).query(points, k=2)
    d = distances[:, 1]
    return float(d.std() / d.mean())


def check_contract(points: np.ndarray, result: Simplification) -> None:
    n = len(points)
    assert isinstance(result, Simplification)
    assert result.indices.dtype == np.int64 and result.representative.dtype == np.int64
    assert result.representative.shape == (n,)
    assert len(result.indices) <= n
    assert np.all(np.diff(result.indices) > 0)  # sorted, unique
    assert result.representative.min() >= 0
    assert result.representative.max() < len(result.indices)
    # kept points represent themselves
    np.testing.assert_array_equal(
        result.representative[result.indices], np.arange(len(result.indices))
    )
    # the representative is the nearest kept point
    kept = points[result.indices]
    best, _ = cKDTree(kept).query(points)
    mine = np.linalg.norm(points - kept[result.representative], axis=1)
    np.testing.assert_allclose(mine, best, rtol=0, atol=1e-12)


@pytest.mark.parametrize("make", [graded_plane, graded_sphere])
def test_non_uniform_cloud_becomes_uniform(make):
    points = make(30_000)
    result = simplify(points, target_points=5_000)
    check_contract(points, result)
    assert 0.85 * 5_000 <= len(result.indices) <= 1.15 * 5_000
    before = nearest_neighbour_cv(points)
    after = nearest_neighbour_cv(points[result.indices])
    assert before > 0.45  # random sampling: CV of nearest-neighbour distances near 0.5
    assert after < 0.5 * before


def test_kept_points_respect_the_spacing_and_cover_the_cloud():
    points = graded_plane(20_000, seed=3)
    result = simplify(points, target_points=2_000)
    kept = points[result.indices]
    distances, _ = cKDTree(kept).query(kept, k=2)
    assert distances[:, 1].min() >= result.spacing * (1 - 1e-9)
    # maximal: every removed point has a kept point within the spacing
    cover = np.linalg.norm(points - kept[result.representative], axis=1)
    assert cover.max() < result.spacing


def test_small_cloud_is_kept_whole():
    points = graded_plane(1_000)
    result = simplify(points, target_points=1_000)
    np.testing.assert_array_equal(result.indices, np.arange(1_000))
    np.testing.assert_array_equal(result.representative, np.arange(1_000))
    assert result.spacing == 0.0
    assert simplify(points, target_points=None).spacing == 0.0


def test_explicit_spacing():
    points = graded_plane(10_000, seed=1)
    result = simplify(points, target_points=None, spacing=0.05)
    check_contract(points, result)
    assert result.spacing == 0.05
    kept = points[result.indices]
    distances, _ = cKDTree(kept).query(kept, k=2)
    assert distances[:, 1].min() >= 0.05
    # a spacing below every distance removes nothing and never upsamples
    tiny = simplify(points, target_points=None, spacing=1e-9)
    assert len(tiny.indices) == len(points) and tiny.spacing == 0.0


def test_seeded_and_deterministic():
    points = graded_sphere(8_000, seed=2)
    a = simplify(points, target_points=1_000, seed=7)
    b = simplify(points, target_points=1_000, seed=7)
    c = simplify(points, target_points=1_000, seed=8)
    np.testing.assert_array_equal(a.indices, b.indices)
    np.testing.assert_array_equal(a.representative, b.representative)
    assert not np.array_equal(a.indices, c.indices)


def test_duplicates_and_companions_follow():
    base = graded_plane(3_000, seed=4)
    points = np.concatenate([base, base])  # every point twice
    labels = np.arange(len(points)) % 3
    result = simplify(points, target_points=500)
    check_contract(points, result)
    kept_labels = labels[result.indices]
    assert kept_labels[result.representative].shape == labels.shape
    # a duplicate pair shares its representative
    np.testing.assert_array_equal(result.representative[:3_000], result.representative[3_000:])


def test_coincident_points_collapse_without_error():
    points = np.zeros((200, 3))
    points[100:] = 1.0
    result = simplify(points, target_points=16)
    check_contract(points, result)
    assert len(result.indices) == 2  # two distinct positions: fewer than the target, never more


@pytest.mark.parametrize(
    ("points", "kwargs", "error"),
    [
        (np.zeros((10, 2)), {}, InputError),
        (np.zeros(30), {}, InputError),
        (np.zeros((0, 3)), {}, InputError),
        (np.array([[0.0, 0.0, np.nan]] * 20), {"target_points": 16}, InputError),
        (np.array([["a", "b", "c"]] * 20), {}, InputError),
        (np.zeros((20, 3)), {"target_points": 15}, ValueError),
        (np.zeros((20, 3)), {"target_points": 16.5}, ValueError),
        (np.zeros((20, 3)), {"spacing": -1.0}, ValueError),
        (np.zeros((20, 3)), {"spacing": np.inf}, ValueError),
    ],
)
def test_validation(points, kwargs, error):
    with pytest.raises(error):
        simplify(points, **kwargs)
