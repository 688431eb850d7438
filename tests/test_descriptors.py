"""CNC descriptors: ~1 on a plane, bimodal across a sharp edge, serialisation orders."""

import numpy as np

from mslcore.descriptors import cnc_descriptors
from mslcore.din import din_neighbourhoods
from mslcore.graph import laplace_graph
from tests.test_din import grid_plane


def folded_sheet(n_side: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Two perpendicular half-planes meeting at x = 0 (a 90° edge) and their exact normals."""
    flat = grid_plane(n_side, spacing=0.02)[:, :2] - 0.5
    left = flat[flat[:, 0] < 0]
    right = flat[flat[:, 0] >= 0]
    points = np.vstack(
        [
            np.column_stack([left[:, 0], left[:, 1], np.zeros(len(left))]),
            np.column_stack([np.zeros(len(right)), right[:, 1], right[:, 0]]),
        ]
    )
    normals = np.vstack(
        [np.tile([0, 0, 1.0], (len(left), 1)), np.tile([1.0, 0, 0], (len(right), 1))]
    )
    return points, normals


def test_cnc_is_one_on_a_plane():
    points = grid_plane(30)
    normals = np.tile([0, 0, -1.0], (len(points), 1))
    graph = laplace_graph(points)
    hood = din_neighbourhoods(graph.adjacency, (40,))[0]
    cnc = cnc_descriptors(points, normals, hood, unit=graph.edge_length)
    assert cnc.shape == (len(points), 40, 1)
    np.testing.assert_allclose(cnc, 1.0, atol=1e-6)


def test_cnc_is_bimodal_across_an_edge():
    points, normals = folded_sheet()
    graph = laplace_graph(points)
    hood = din_neighbourhoods(graph.adjacency, (64,))[0]
    cnc = cnc_descriptors(points, normals, hood, unit=graph.edge_length)[..., 0]
    on_edge = np.abs(points[:, 0]) + np.abs(points[:, 2]) < 0.025
    far = np.abs(points[:, 0]) + np.abs(points[:, 2]) > 0.3
    values = cnc[on_edge].ravel()
    assert (
        np.mean(values > 0.99) > 0.3 and np.mean(values < 0.01) > 0.3
    )  # two modes, nothing between
    assert np.mean((values > 0.01) & (values < 0.99)) < 0.01
    np.testing.assert_allclose(cnc[far], 1.0)


def test_distance_serialisation_sorts_by_distance_and_value_by_cnc():
    points, normals = folded_sheet()
    graph = laplace_graph(points)
    hood = din_neighbourhoods(graph.adjacency, (40,))[0]
    by_distance = cnc_descriptors(
        points, normals, hood, unit=graph.edge_length, features=("cnc", "distance", "level")
    )
    assert (np.diff(by_distance[..., 1], axis=1) >= 0).all()
    assert by_distance[..., 1].mean() > 0.5  # distances are in units of the mean graph edge
    by_value = cnc_descriptors(points, normals, hood, unit=graph.edge_length, serialization="value")
    assert (np.diff(by_value[..., 0], axis=1) <= 0).all()
    # the same multiset of values either way
    np.testing.assert_allclose(np.sort(by_value[..., 0], 1), np.sort(by_distance[..., 0], 1))


def test_levels_channel_matches_the_neighbourhood():
    points, normals = folded_sheet()
    graph = laplace_graph(points)
    hood = din_neighbourhoods(graph.adjacency, (40,))[0]
    desc = cnc_descriptors(points, normals, hood, unit=graph.edge_length, features=("cnc", "level"))
    np.testing.assert_array_equal(np.sort(desc[..., 1], 1), np.sort(hood.levels, 1))


def test_height_is_zero_on_a_plane_and_grows_across_an_edge():
    points, normals = folded_sheet()
    graph = laplace_graph(points)
    hood = din_neighbourhoods(graph.adjacency, (64,))[0]
    desc = cnc_descriptors(
        points, normals, hood, unit=graph.edge_length, features=("cnc", "height")
    )
    far = np.abs(points[:, 0]) + np.abs(points[:, 2]) > 0.3
    np.testing.assert_allclose(desc[far][..., 1], 0.0, atol=1e-9)
    on_edge = np.abs(points[:, 0]) + np.abs(points[:, 2]) < 0.025
    other_face = desc[on_edge][..., 0] < 0.5
    assert desc[on_edge][..., 1][other_face].mean() > 1.0


def test_neighbourhood_eigenvalues_flat_on_a_plane_and_raised_on_an_edge():
    from mslcore.descriptors import neighbourhood_eigenvalues

    points, _ = folded_sheet()
    graph = laplace_graph(points)
    hood = din_neighbourhoods(graph.adjacency, (40,))[0]
    ratios = neighbourhood_eigenvalues(points, hood)
    far = np.abs(points[:, 0]) + np.abs(points[:, 2]) > 0.3
    on_edge = np.abs(points[:, 0]) + np.abs(points[:, 2]) < 0.025
    assert ratios[far, 0].max() < 1e-6
    assert ratios[on_edge, 0].mean() > 0.02
    assert (ratios[:, 0] <= ratios[:, 1] + 1e-7).all()


def test_smooth_cnc_channel_uses_the_second_normals_and_is_required():
    import pytest

    points, normals = folded_sheet()
    graph = laplace_graph(points)
    hood = din_neighbourhoods(graph.adjacency, (40,))[0]
    flat = np.tile([0, 0, 1.0], (len(points), 1))
    desc = cnc_descriptors(
        points,
        normals,
        hood,
        unit=graph.edge_length,
        features=("cnc", "cnc_smooth"),
        smooth_normals=flat,
    )
    np.testing.assert_allclose(desc[..., 1], 1.0)  # every smooth normal agrees with every other
    assert desc[..., 0].min() < 0.01  # the sharp normals do not
    with pytest.raises(ValueError, match="smooth_normals"):
        cnc_descriptors(
            points, normals, hood, unit=graph.edge_length, features=("cnc", "cnc_smooth")
        )
