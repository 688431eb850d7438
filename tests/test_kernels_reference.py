"""The fused neighbourhood kernel against the per-quantity kernels it replaced
(``tests/reference_kernels.py``): the shipped network was trained on the latter's values."""

import numpy as np
import pytest

from mslcore.config import FEATURES, DetectConfig
from mslcore.descriptors import cnc_descriptors, neighbourhood_eigenvalues
from mslcore.din import din_neighbourhoods
from mslcore.evaluation.benchmark import benchmark_cloud
from mslcore.graph import laplace_graph
from mslcore.pipeline import compute_features
from tests.reference_kernels import _descriptor_kernel, _eigen_kernel, reference_describe
from tests.test_descriptors import folded_sheet
from tests.test_din import grid_plane


@pytest.fixture(scope="module")
def features():
    config = DetectConfig(target_points=10_000, roughness=True, edge_fit=True)
    return compute_features(benchmark_cloud(3_000, seed=3), config=config)


def test_descriptor_rows_equal_the_reference_kernels(features):
    rows = slice(500, 2_100)
    np.testing.assert_allclose(
        features.describe(rows), reference_describe(features, rows), rtol=1e-6, atol=1e-7
    )


@pytest.mark.parametrize(
    "changes",
    [
        {"eigenvalues": False, "roughness": False},
        {"edge_fit": False, "features": ("cnc", "level")},
        {"scales": (64, 24), "serialization": "value", "neighbourhood": "knn"},
    ],
)
def test_descriptor_layouts_without_some_inputs_equal_the_reference(changes):
    """Every scale's block where the config puts it, whichever inputs it leaves out, with the
    scales in any order (each from the same pass over the largest neighbourhood)."""
    config = DetectConfig(target_points=10_000).with_(**changes)
    features = compute_features(benchmark_cloud(2_000, seed=5), config=config)
    rows = slice(100, 900)
    described = features.describe(rows)
    assert described.shape == (800, features.width)
    np.testing.assert_allclose(described, reference_describe(features, rows), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("serialization", ["distance", "value"])
@pytest.mark.parametrize("sheet", ["grid", "fold"])
def test_cnc_rows_equal_the_reference_on_tied_distances(serialization, sheet):
    """Grids tie many distances exactly (and |cos| values, for "value"): the order among ties
    stays the slot order, as the reference's stable insertion sort leaves it."""
    if sheet == "grid":
        points = grid_plane(40)
        normals = np.tile([0, 0, 1.0], (len(points), 1))
    else:
        points, normals = folded_sheet(40)
    graph = laplace_graph(points)
    hood = din_neighbourhoods(graph.adjacency, (64,))[0]
    new = cnc_descriptors(
        points,
        normals,
        hood,
        unit=0.7,
        serialization=serialization,
        features=FEATURES,
        smooth_normals=normals[::-1].copy(),
    )
    old = np.empty_like(new)
    _descriptor_kernel(
        points,
        normals,
        normals[::-1].copy(),
        hood.indices,
        hood.levels,
        0.7,
        serialization == "value",
        np.arange(len(FEATURES)),
        old,
        0,
    )
    np.testing.assert_allclose(new, old, rtol=1e-6, atol=1e-7)
    ratios = neighbourhood_eigenvalues(points, hood)
    np.testing.assert_allclose(ratios, _eigen_kernel(points, hood.indices, 0), atol=1e-7)


def test_robust_and_pca_normals_in_one_pass_equal_the_two_calls(features):
    from scipy.spatial import cKDTree

    from mslcore.normals import pca_normals, robust_and_pca_normals, robust_normals

    points = features.points
    neighbours = cKDTree(points).query(points, k=32)[1]
    robust, pca = robust_and_pca_normals(points, k=16, pca_k=32, neighbours=neighbours)
    np.testing.assert_array_equal(robust, robust_normals(points, k=16, neighbours=neighbours))
    np.testing.assert_array_equal(pca, pca_normals(points, k=32, neighbours=neighbours))


@pytest.mark.parametrize("k", [1, 7, 32])
def test_grid_knn_query_matches_the_kd_tree(k):
    from scipy.spatial import cKDTree

    from mslcore.graph import knn_query
    from mslcore.morton import spatial_order

    rng = np.random.default_rng(0)
    cloud = benchmark_cloud(4_000, seed=5)
    # in random order, and in spatial order (each row's search bounded by the row before's)
    for points in (cloud, cloud[spatial_order(cloud)], rng.random((3_000, 3)) * [1, 5, 0.01]):
        dist, index = knn_query(points, k)
        expected = cKDTree(points).query(points, k=k)
        np.testing.assert_array_equal(index, np.asarray(expected[1]).reshape(len(points), k))
        np.testing.assert_array_equal(dist, np.asarray(expected[0]).reshape(len(points), k))


def test_grid_knn_query_on_ties_duplicates_and_all_points():
    from scipy.spatial import cKDTree

    from mslcore.graph import knn_query

    grid = grid_plane(20)
    dist, _ = knn_query(grid, 9)  # ties everywhere: the distances still agree
    np.testing.assert_array_equal(dist, cKDTree(grid).query(grid, k=9)[0])
    twice = np.vstack([grid, grid])
    dist, index = knn_query(twice, 2)
    assert (dist == 0).all() and (
        index % len(grid) == np.arange(len(twice))[:, None] % len(grid)
    ).all()
    dist, index = knn_query(grid[:10], 10)
    assert (np.sort(index, axis=1) == np.arange(10)).all()
    with pytest.raises(ValueError, match="k must be"):
        knn_query(grid[:10], 11)


def test_a_wider_grid_query_with_the_same_cells_starts_with_the_narrower_answer():
    # the outlier test reads one more neighbour than the features from the same query
    from mslcore.graph import knn_query

    lattice = np.stack(np.meshgrid(*[np.arange(8.0)] * 3), axis=-1).reshape(-1, 3)  # exact ties
    for points in (lattice, grid_plane(20), benchmark_cloud(4_000, seed=5)):
        narrow = knn_query(points, 32)
        wide = knn_query(points, 33, cell_k=32)
        np.testing.assert_array_equal(wide[0][:, :32], narrow[0])
        np.testing.assert_array_equal(wide[1][:, :32], narrow[1])
    with pytest.raises(ValueError, match="cell_k must be"):
        knn_query(points, 3, cell_k=0)


def test_the_knn_of_a_subset_read_from_the_whole_clouds_is_its_own_query():
    """Points left out of a cloud after its k-NN was queried (outliers) are dropped from the
    rows; rows that lose more than the spare columns (here: a row beside a removed clump) are
    queried again, and the answer is the subset's own, on the grid and on the k-d tree."""
    from scipy.spatial import cKDTree

    from mslcore.graph import knn_query, knn_subset

    rng = np.random.default_rng(4)
    cloud = benchmark_cloud(4_000, seed=5)
    clump = cloud[17] + rng.normal(scale=1e-4, size=(12, 3))  # every neighbour of row 17
    far = [[1e3, 0.0, 0.0]]  # stretches the box: the k-d tree answers instead of the grid
    for points in (np.vstack([cloud, clump]), np.vstack([cloud, clump, far])):
        gone = np.zeros(len(points), dtype=bool)
        gone[len(cloud) :] = True
        gone[rng.choice(len(cloud), 200, replace=False)] = True
        kept = np.flatnonzero(~gone)
        whole = knn_query(points, 33, cell_k=32)
        rows = np.array([17, 3, 900])
        some = knn_query(points, 32, rows=rows)
        np.testing.assert_array_equal(some[0], whole[0][rows, :32])
        np.testing.assert_array_equal(some[1], whole[1][rows, :32])
        dist, index = knn_subset(points[kept], whole, kept, 32)  # in whole's arrays
        expected = cKDTree(points[kept]).query(points[kept], k=32)
        np.testing.assert_array_equal(dist, expected[0])
        np.testing.assert_array_equal(index, expected[1])


def test_grid_knn_query_of_a_far_cluster_on_a_thin_grid_is_quick():
    # five points 1e5 away along x: 1250 shells of cells to reach the others, each once a
    # loop over every cell of the shell (in the grid or not): minutes
    import time

    from scipy.spatial import cKDTree

    from mslcore.graph import knn_query

    points = np.random.default_rng(0).random((3_000, 3))
    points[:5] = [1e5, 0.0, 0.0]
    knn_query(points[5:], 20)  # compiled (or loaded from numba's cache) before the clock
    start = time.perf_counter()
    dist, _ = knn_query(points, 20)
    assert time.perf_counter() - start < 5.0  # 0.02-0.04 s here; minutes when it loops shells
    np.testing.assert_array_equal(dist, cKDTree(points).query(points, k=20)[0])


@pytest.mark.parametrize("far", ["stray", "second part"])
def test_grid_knn_query_of_a_crowded_grid_is_quick_and_exact(far):
    """A stray point 1,000 radii off a sphere, or a second sphere 50 radii away, stretches the
    box: the grid's cells would hold the whole sphere and every query read all of it (on 100k
    points, 32 neighbours, about 5 s, quadratic in n); the k-d tree answers in a fraction."""
    import time

    from scipy.spatial import cKDTree

    from mslcore.graph import knn_query

    sphere = np.random.default_rng(1).normal(size=(100_000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    if far == "stray":
        points = np.vstack([sphere, [[1e3, 0.0, 0.0]]])
    else:
        points = np.vstack([sphere[::2], sphere[1::2] + 50.0])
    knn_query(sphere[:2_000], 32)  # compiled (or loaded from numba's cache) before the clock
    start = time.perf_counter()
    expected = cKDTree(points).query(points, k=32)[0]
    tree_s = time.perf_counter() - start
    start = time.perf_counter()
    dist, index = knn_query(points, 32)
    knn_s = time.perf_counter() - start
    # against the tree in the same process, so a busy machine slows both: the crowded grid
    # took about 10 times the tree's time, the grid as it is 0.9-1.6 times
    assert knn_s < 4 * tree_s, f"grid {knn_s:.2f} s, k-d tree {tree_s:.2f} s"
    np.testing.assert_array_equal(dist, expected)
    assert index.dtype == np.int64 and index.shape == (len(points), 32)


def test_bounds_are_numpys_minima_and_maxima_along_axis_0():
    from mslcore.bounds import bounding_extent, bounds

    rng = np.random.default_rng(3)
    for points in (rng.normal(size=(1_001, 3)), rng.random((7, 2)).astype(np.float32)):
        lower, upper = bounds(points)
        np.testing.assert_array_equal(lower, points.min(axis=0))
        np.testing.assert_array_equal(upper, points.max(axis=0))
        expected = points.max(axis=0).astype(np.float64) - points.min(axis=0)  # in float64
        np.testing.assert_array_equal(bounding_extent(points), expected)
    with pytest.raises(ValueError, match="non-empty"):
        bounds(np.zeros((0, 3)))


def _morton_reference(points: np.ndarray) -> np.ndarray:
    """The Morton order by its definition: 10-bit cells over the box's longest side, the
    codes' bits interleaved x, y, z from the lowest, a stable argsort of the codes."""
    span = np.ptp(points, axis=0).max()
    cells = ((points - points.min(axis=0)) / (span if span > 0 else 1.0) * 1023).astype(np.uint64)
    code = np.zeros(len(points), dtype=np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((cells[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


def test_spatial_order_is_the_stable_morton_order_ties_and_degenerate_boxes_included():
    from mslcore.morton import spatial_order

    rng = np.random.default_rng(3)
    clouds = [
        rng.normal(size=(4000, 3)),
        np.round(rng.normal(size=(4000, 3)), 1),  # many points share a cell: ties
        np.tile(rng.normal(size=(40, 3)), (25, 1)),  # exact duplicates
        rng.normal(size=(500, 3)) * 1e-3 + 1e7,  # far from the origin
        np.zeros((7, 3)),  # a box of no size
        np.ones((1, 3)),
    ]
    for cloud in clouds:
        order = spatial_order(cloud)
        assert order.dtype == np.int64
        assert np.array_equal(order, _morton_reference(cloud)), cloud.shape
    assert spatial_order(np.zeros((0, 3))).shape == (0,)


def test_spatial_order_keeps_a_part_in_order_beside_two_far_strays():
    """Two points 16,000 units off a unit part once put the whole part in one cell of the
    Morton grid, so its order was the input order: each step between consecutive points was
    as long as the part is wide."""
    from mslcore.morton import spatial_order

    rng = np.random.default_rng(4)
    part = rng.random((20_000, 3))
    cloud = np.vstack([part, [[-11_581.0, -2_758.0, 112.0], [-16_566.0, -90.0, -13_525.0]]])
    order = spatial_order(cloud)
    assert np.array_equal(np.sort(order), np.arange(len(cloud)))
    bulk = order[order < len(part)]
    steps = np.linalg.norm(np.diff(part[bulk], axis=0), axis=1)
    alone = np.linalg.norm(np.diff(part[spatial_order(part)], axis=0), axis=1)
    assert steps.mean() < 1.5 * alone.mean() < 0.1


def test_spatial_order_keeps_two_far_parts_each_in_order():
    """Two unit parts 10,000 units apart: each filled a cell or two of the grid, whose order
    was the input order; the finer grid that a crowded cell calls for orders them again."""
    from mslcore.morton import spatial_order

    rng = np.random.default_rng(5)
    part = rng.random((6_000, 3))
    cloud = np.vstack([part, rng.random((6_000, 3)) + 10_000.0])
    order = spatial_order(cloud)
    assert np.array_equal(np.sort(order), np.arange(len(cloud)))
    first = order[order < len(part)]
    steps = np.linalg.norm(np.diff(part[first], axis=0), axis=1)
    alone = np.linalg.norm(np.diff(part[spatial_order(part)], axis=0), axis=1)
    assert steps.mean() < 1.5 * alone.mean() and alone.mean() < 0.1


def _scipy_laplace(points: np.ndarray, k: int):
    """The Laplace graph as first written, with scipy's sparse operations."""
    import scipy.sparse as sp
    from scipy.spatial import cKDTree

    n = len(points)
    dist, idx = cKDTree(points).query(points, k=k + 1)
    dist, idx = dist[:, 1:], idx[:, 1:]
    directed = sp.csr_matrix((dist.ravel(), (np.repeat(np.arange(n), k), idx.ravel())), (n, n))
    adjacency = directed.maximum(directed.T).tocsr()
    adjacency.sort_indices()
    return adjacency


def test_laplace_graph_equals_scipys_symmetrised_knn_matrix():
    # coincident points too: scipy's maximum drops their zero-length edges
    from mslcore.morton import spatial_order

    cloud = benchmark_cloud(3_000, seed=2)
    twins = cloud.copy()
    twins[100:140] = twins[140:180]
    for points in (cloud, cloud[spatial_order(cloud)], twins, grid_plane(30)):
        for k in (3, 6):
            expected = _scipy_laplace(points, k)
            found = laplace_graph(points, k=k).adjacency
            assert found.has_sorted_indices
            np.testing.assert_array_equal(found.indptr, expected.indptr)
            np.testing.assert_array_equal(found.indices, expected.indices)
            np.testing.assert_array_equal(found.data, expected.data)
