"""Two-plane fit: exact distance to a fold's edge line, the cap and |cos| 1 on a plane."""

import numpy as np
import pytest

from mslcore.config import EDGE_FIT_CAP
from mslcore.din import din_neighbourhoods
from mslcore.edgefit import edge_fit
from mslcore.graph import laplace_graph
from tests.test_descriptors import folded_sheet
from tests.test_din import grid_plane

SPACING = 0.02  # folded_sheet's grid step


def test_distance_to_a_folds_edge_is_exact_near_it():
    points, normals = folded_sheet()
    hood = din_neighbourhoods(laplace_graph(points).adjacency, (40,))[0]
    fit = edge_fit(points, normals, hood, unit=SPACING)
    true = (np.abs(points[:, 0]) + np.abs(points[:, 2])) / SPACING  # one of x, z is 0
    interior = np.abs(points[:, 1]) < 0.35  # clear of the sheet's open ends
    near = interior & (true <= 2.0)
    np.testing.assert_allclose(fit[near, 0], true[near], atol=0.05)
    np.testing.assert_allclose(fit[near, 1], 0.0, atol=1e-6)  # perpendicular planes
    np.testing.assert_allclose(fit[near, 2], 0.0, atol=1e-6)  # both faces exactly planar
    far = interior & (true > 6.0)
    np.testing.assert_allclose(fit[far, 0], EDGE_FIT_CAP)  # one plane only: no edge
    assert (fit[:, 0] <= EDGE_FIT_CAP).all()


def test_a_noisy_plane_reads_no_edge_and_its_noise_as_residual():
    rng = np.random.default_rng(0)
    points = grid_plane(30, spacing=SPACING)
    points[:, 2] += rng.normal(scale=0.1 * SPACING, size=len(points))
    normals = np.tile([0, 0, 1.0], (len(points), 1))
    hood = din_neighbourhoods(laplace_graph(points).adjacency, (40,))[0]
    fit = edge_fit(points, normals, hood, unit=SPACING)
    np.testing.assert_allclose(fit[:, 0], EDGE_FIT_CAP)
    np.testing.assert_allclose(fit[:, 1], 1.0)
    assert 0.05 < np.median(fit[:, 2]) < 0.15  # ~ the noise's 0.1 spacing


def test_rows_slice_matches_the_whole_and_unit_is_checked():
    points, normals = folded_sheet()
    hood = din_neighbourhoods(laplace_graph(points).adjacency, (40,))[0]
    whole = edge_fit(points, normals, hood, unit=SPACING)
    part = edge_fit(points, normals, hood, unit=SPACING, rows=slice(100, 300))
    np.testing.assert_array_equal(part, whole[100:300])
    with pytest.raises(ValueError, match="unit"):
        edge_fit(points, normals, hood, unit=0.0)


def test_several_normal_sets_fit_in_one_pass_as_they_would_one_by_one():
    points, normals = folded_sheet()
    tilted = normals + 0.05 * np.random.default_rng(2).standard_normal(normals.shape)
    tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
    hood = din_neighbourhoods(laplace_graph(points).adjacency, (40,))[0]
    both = edge_fit(points, np.stack([normals, tilted]), hood, unit=SPACING)
    assert both.shape == (len(points), 6)
    np.testing.assert_array_equal(both[:, :3], edge_fit(points, normals, hood, unit=SPACING))
    np.testing.assert_array_equal(both[:, 3:], edge_fit(points, tilted, hood, unit=SPACING))


def test_a_patch_whose_normals_all_join_the_seeds_group_reads_one_plane():
    # float32-rounded normals of a flat patch: every entry may end up nearer the seed's group
    # than the centre's (a division by zero once); the fit must stay finite and read no edge
    points = grid_plane(30, spacing=SPACING)
    rng = np.random.default_rng(3)
    normals = np.tile([0.16826, -0.76374, 0.62320], (len(points), 1))
    normals += 1e-8 * rng.standard_normal(normals.shape)
    normals = (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)
    hood = din_neighbourhoods(laplace_graph(points).adjacency, (40,))[0]
    fit = edge_fit(points, normals, hood, unit=SPACING)
    assert np.isfinite(fit).all()
    np.testing.assert_allclose(fit[:, 0], EDGE_FIT_CAP)
