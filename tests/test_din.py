"""DIN and the Laplace graph on shapes with known geometry."""

import numpy as np
import pytest
import scipy.sparse as sp

from mslcore.din import din_neighbourhoods, knn_neighbourhoods
from mslcore.graph import laplace_graph


def grid_plane(n_side: int, z: float = 0.0, spacing: float = 1.0) -> np.ndarray:
    u, v = np.meshgrid(np.arange(n_side), np.arange(n_side))
    jitter = np.random.default_rng(0).normal(scale=0.05, size=(n_side * n_side, 2))
    xy = np.column_stack([u.ravel(), v.ravel()]) + jitter
    return np.column_stack([xy * spacing, np.full(len(xy), z)])


def cube_surface(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.5, 0.5, (n, 3))
    axis = rng.integers(0, 3, n)
    points[np.arange(n), axis] = rng.choice([-0.5, 0.5], n)
    return points


def test_graph_is_symmetric_with_at_least_k_neighbours():
    graph = laplace_graph(cube_surface(3000), k=6)
    adjacency = graph.adjacency
    assert (adjacency != adjacency.T).nnz == 0
    degree = np.diff(adjacency.indptr)
    assert degree.min() >= 6
    assert adjacency.diagonal().sum() == 0
    assert graph.edge_length > 0


def test_graph_refuses_too_few_points():
    with pytest.raises(ValueError, match="more than k"):
        laplace_graph(np.random.default_rng(0).random((5, 3)), k=6)


def test_din_sizes_exact_unique_and_exclude_centre():
    graph = laplace_graph(cube_surface(4000), k=6)
    hoods = din_neighbourhoods(graph.adjacency, (40, 64, 96), seed=3)
    centre = np.arange(4000)[:, None]
    for hood, s in zip(hoods, (40, 64, 96)):
        assert hood.indices.shape == (4000, s)
        ordered = np.sort(hood.indices, axis=1)
        assert not (ordered[:, 1:] == ordered[:, :-1]).any()
        assert not (hood.indices == centre).any()
        assert not hood.padded.any()


def test_each_neighbourhood_is_the_start_of_the_larger_ones_whatever_else_is_asked():
    """A size's neighbourhood (as a set) depends on the size alone, not on the other scales
    asked for, and is the first entries of every larger one: one (n, S) array holds all."""
    graph = laplace_graph(cube_surface(4000), k=6)
    hoods = din_neighbourhoods(graph.adjacency, (40, 64, 96), seed=3)
    for small, s in zip(hoods[:2], (40, 64)):
        np.testing.assert_array_equal(small.indices, hoods[2].indices[:, :s])
        np.testing.assert_array_equal(small.levels, hoods[2].levels[:, :s])
    for s, hood in zip((40, 64, 96), hoods):
        alone = din_neighbourhoods(graph.adjacency, (s,), seed=3)[0]
        np.testing.assert_array_equal(np.sort(alone.indices), np.sort(hood.indices))
    reversed_order = din_neighbourhoods(graph.adjacency, (96, 40), seed=3)
    np.testing.assert_array_equal(reversed_order[1].indices, hoods[0].indices)
    # the thinning still draws: the last wavefront's picks differ between seeds
    other = din_neighbourhoods(graph.adjacency, (64,), seed=4)[0]
    assert (np.sort(other.indices, axis=1) != np.sort(hoods[1].indices, axis=1)).any()


def test_ring_levels_grow_with_scale_on_a_cube():
    graph = laplace_graph(cube_surface(6000), k=6)
    hoods = din_neighbourhoods(graph.adjacency, (40, 64, 96))
    reach = [hood.levels.max(axis=1).mean() for hood in hoods]
    assert reach[0] < reach[1] < reach[2]
    assert hoods[0].levels.min() == 1


def test_din_is_reproducible_and_seeded():
    graph = laplace_graph(cube_surface(3000), k=6)
    a = din_neighbourhoods(graph.adjacency, (40,), seed=1)[0].indices
    b = din_neighbourhoods(graph.adjacency, (40,), seed=1)[0].indices
    c = din_neighbourhoods(graph.adjacency, (40,), seed=2)[0].indices
    assert (a == b).all()
    assert not (np.sort(a, 1) == np.sort(c, 1)).all()


def test_din_does_not_depend_on_the_thread_count():
    import numba

    graph = laplace_graph(cube_surface(20_000), k=6)  # 64 blocks of centres over the threads
    many = din_neighbourhoods(graph.adjacency, (40, 96), seed=3)
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        one = din_neighbourhoods(graph.adjacency, (40, 96), seed=3)
    finally:
        numba.set_num_threads(threads)
    for a, b in zip(many, one):
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.levels, b.levels)


def test_din_of_the_first_centres_only_is_the_first_rows_of_the_whole_answer():
    # a tile's halo points are walked through, never described
    adjacency = laplace_graph(cube_surface(3_000, seed=4), k=6).adjacency
    whole = din_neighbourhoods(adjacency, (10, 30), seed=2)
    core = din_neighbourhoods(adjacency, (10, 30), seed=2, centres=1_000)
    for a, b in zip(whole, core):
        assert b.indices.shape == (1_000, a.indices.shape[1])
        np.testing.assert_array_equal(b.indices, a.indices[:1_000])
        np.testing.assert_array_equal(b.levels, a.levels[:1_000])
        np.testing.assert_array_equal(b.padded, a.padded[:1_000])
    assert din_neighbourhoods(adjacency, (10,), centres=0)[0].indices.shape == (0, 10)
    with pytest.raises(ValueError, match="centres"):
        din_neighbourhoods(adjacency, (10,), centres=3_001)


def test_din_is_a_union_of_whole_wavefronts_plus_part_of_the_next():
    graph = laplace_graph(grid_plane(40), k=6)
    hood = din_neighbourhoods(graph.adjacency, (40,))[0]
    # BFS distances from point 820 (mid plane) over the graph
    levels = sp.csgraph.shortest_path(graph.adjacency, indices=[820], unweighted=True)[0]
    chosen = levels[hood.indices[820]]
    assert (chosen == hood.levels[820]).all()
    last = chosen.max()
    assert np.count_nonzero(levels[(levels > 0)] < last) == np.count_nonzero(chosen < last)


def test_small_components_are_padded_cyclically():
    rng = np.random.default_rng(0)
    blob = rng.normal(size=(30, 3)) * 0.01 + 100.0  # a far-away 30-point component
    points = np.vstack([cube_surface(2000), blob])
    graph = laplace_graph(points, k=6)
    hood = din_neighbourhoods(graph.adjacency, (40,))[0]
    assert hood.padded[-30:].all()
    assert not hood.padded[:2000].any()
    assert np.isin(hood.indices[-1], np.arange(2000, 2030)).all()


def test_din_stays_on_its_plate_where_knn_jumps_the_gap():
    top, bottom = grid_plane(60, z=0.0), grid_plane(60, z=1.5)  # gap 1.5 spacings
    points = np.vstack([top, bottom])
    graph = laplace_graph(points, k=6)
    din = din_neighbourhoods(graph.adjacency, (96,))[0].indices
    knn = knn_neighbourhoods(points, (96,))[0].indices
    centre = np.arange(len(top))
    din_cross = np.mean(din[centre] >= len(top))
    knn_cross = np.mean(knn[centre] >= len(top))
    assert knn_cross > 0.3
    assert din_cross < 0.25 * knn_cross


def test_knn_neighbourhoods_are_nearest_first():
    points = cube_surface(2000)
    hood = knn_neighbourhoods(points, (40,))[0]
    dist = np.linalg.norm(points[hood.indices] - points[:, None], axis=2)
    assert (np.diff(dist, axis=1) >= -1e-12).all()
