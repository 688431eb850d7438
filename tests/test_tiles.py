"""Tiles: the k-d plan, halos, and tiled detection equal to whole-cloud detection."""

import numpy as np
import pytest
import scipy.sparse as sp

from mslcore import DetectConfig, detect
from mslcore.evaluation.metrics import f1_score
from mslcore.tiles import plan_tiles, refine_tiles, tile_region
from mslcore.training.synthetic import make_mesh, sample_cloud


def test_plan_puts_every_point_in_exactly_one_box_of_at_most_tile_points():
    rng = np.random.default_rng(0)
    points = rng.random((20_000, 3)) * [4.0, 1.0, 0.2]
    points[:3000] = points[0]  # many equal coordinates on a split plane
    plan = plan_tiles(points, tile_points=1_500)
    assert plan.n_tiles == 14  # the fewest tiles of 1,500 (not 16, the next power of two)
    sizes = np.diff(plan.starts)
    assert sizes.max() - sizes.min() <= 1  # about equal: 1,428 or 1,429 points each
    np.testing.assert_array_equal(np.sort(plan.order), np.arange(len(points)))
    for t in range(plan.n_tiles):
        core = plan.core(t)
        assert 0 < len(core) <= 1_500
        assert (np.diff(core) > 0).all()
        inside = (points[core] >= plan.lower[t]) & (points[core] <= plan.upper[t])
        assert inside.all()
    again = plan_tiles(points, tile_points=1_500)
    np.testing.assert_array_equal(again.order, plan.order)


def test_a_small_cloud_is_one_tile_and_bad_sizes_are_refused():
    points = np.random.default_rng(1).random((100, 3))
    assert plan_tiles(points, tile_points=100).n_tiles == 1
    with pytest.raises(ValueError, match="tile_points"):
        plan_tiles(points, tile_points=0)
    with pytest.raises(ValueError, match="tile_points"):
        DetectConfig(tile_points=10)


def test_a_tiles_halo_is_every_other_point_within_the_halo_of_its_box():
    points = np.random.default_rng(2).random((8_000, 3))
    plan = plan_tiles(points, tile_points=1_000)
    for t in (0, plan.n_tiles // 2):
        region = tile_region(points, plan, t, halo=0.05)
        core = plan.core(t)
        np.testing.assert_array_equal(region[: len(core)], core)
        near = np.all((points >= plan.lower[t] - 0.05) & (points <= plan.upper[t] + 0.05), axis=1)
        expected = np.setdiff1d(np.flatnonzero(near), core)
        np.testing.assert_array_equal(region[len(core) :], expected)
        # sought among finer cells of the tiles instead: the same answer
        cells = refine_tiles(points, plan, cell_points=64)
        assert cells.cells.n_tiles > 4 * plan.n_tiles
        np.testing.assert_array_equal(tile_region(points, plan, t, halo=0.05, cells=cells), region)


def test_a_tiles_halo_is_as_wide_as_its_core_points_reach_past_its_box():
    """A core point's dependence (its ``core_reach`` ball) must lie in the region; a point deep
    inside its tile may reach far without widening the halo, and no halo is needed beyond
    the cloud's own bounding box."""
    from mslcore.tiles import halo_needed

    points = np.random.default_rng(3).random((4_000, 3))
    plan = plan_tiles(points, tile_points=2_000)  # two tiles, one split
    assert plan.n_tiles == 2
    axis = int(np.flatnonzero(plan.upper[0] < plan.upper[1])[0])
    core = points[plan.core(0)]
    cut = plan.upper[0, axis]  # the one face of tile 0 inside the cloud
    gap = cut - core[:, axis]
    assert halo_needed(core, np.zeros(len(core)), plan, 0) == 0.0
    assert halo_needed(core, np.full(len(core), 0.1), plan, 0) == pytest.approx(
        0.1 - gap.min(), rel=1e-5
    )
    deep = np.where(gap > 0.3, 0.3, 0.0)  # far reaches, each ball inside the tile
    assert halo_needed(core, deep, plan, 0) == 0.0
    huge = np.full(len(core), 5.0)  # past the whole cloud: the cloud's far side is enough
    assert halo_needed(core, huge, plan, 0) == pytest.approx(plan.upper[1, axis] - cut, rel=1e-5)
    # what the halo holds: every point within a core point's reach
    reach = np.random.default_rng(4).random(len(core)) * 0.08
    region = tile_region(points, plan, 0, halo_needed(core, reach, plan, 0))
    held = np.zeros(len(points), dtype=bool)
    held[region] = True
    for i in np.argsort(gap)[:50]:  # the points nearest the inner face
        within = np.linalg.norm(points - core[i], axis=1) <= reach[i]
        assert held[within].all()


def test_specks_are_counted_across_tile_borders_as_over_the_whole_graph():
    from mslcore.pipeline import drop_specks, speck_free

    rng = np.random.default_rng(3)
    n = 2_000
    rows, cols = rng.integers(0, n, 3_000), rng.integers(0, n, 3_000)
    adjacency = sp.coo_matrix((np.ones(3_000), (rows, cols)), shape=(n, n)).tocsr()
    adjacency = (adjacency + adjacency.T).tocsr()
    sharp = rng.random(n) < 0.4
    # the edges a tiled run keeps: from each sharp point to all its neighbours
    start = np.repeat(np.arange(n), np.diff(adjacency.indptr))
    edges = np.stack([start, adjacency.indices])[:, sharp[start]]
    for size in (0, 2, 3, 6):
        np.testing.assert_array_equal(
            speck_free(sharp, edges, size), drop_specks(adjacency, sharp, size)
        )


@pytest.fixture(scope="module")
def nonuniform_part():
    mesh, segments = make_mesh(5)  # a part with sharp edges
    return sample_cloud(mesh, segments, 60_000, sampling="nonuniform", seed=5)


def test_tiled_detection_equals_the_whole_cloud_detection(nonuniform_part):
    """The seam test: 8 tiles against one, on a 6x non-uniform sampling (whose sparse side
    needs wider halos than the first guess: the halo check must grow them)."""
    cloud = nonuniform_part
    whole = detect(cloud.points)
    tiled = detect(cloud.points, config=DetectConfig(tile_points=8_000))
    assert whole.tiles == 1 and tiled.tiles >= 8
    assert np.mean(tiled.labels == whole.labels) >= 0.999
    difference = np.abs(tiled.sharpness - whole.sharpness)
    assert np.mean(difference <= 0.02) >= 0.999
    assert np.mean(difference == 0.0) >= 0.999  # the same numbers, not just close ones
    # points near a tile border (within 5 h: those a short halo would hurt first) lose nothing
    from mslcore.tiles import plan_tiles

    plan = plan_tiles(cloud.points, tile_points=8_000)
    border = np.zeros(len(cloud.points), dtype=bool)
    for t in range(plan.n_tiles):
        core = plan.core(t)
        gap = np.minimum(cloud.points[core] - plan.lower[t], plan.upper[t] - cloud.points[core])
        border[core] = gap.min(axis=1) < 5 * cloud.spacing
    assert 0.1 < border.mean() < 0.9
    f1_border = f1_score(cloud.labels[border], tiled.labels[border])
    assert f1_border >= f1_score(cloud.labels[border], whole.labels[border]) - 0.005
    assert f1_border > 0.8


def test_the_survey_of_a_large_cloud_measures_what_the_whole_cloud_does(
    nonuniform_part, monkeypatch
):
    from mslcore import features
    from mslcore.config import FEATURE_FIELDS
    from mslcore.model import load_model

    model = load_model()
    config = DetectConfig().with_(**{f: getattr(model.config, f) for f in FEATURE_FIELDS})
    points = nonuniform_part.points
    whole = features.compute_features(points, config=config)
    plan = plan_tiles(points, tile_points=8_000)
    spacing = features.rough_spacing(points)
    assert spacing == pytest.approx(whole.unit, rel=0.15)  # only sizes halos
    every = features.survey_scale(points, plan, config=config, spacing=spacing)
    assert every.unit == pytest.approx(whole.unit, rel=1e-9)
    assert every.roughness == pytest.approx(whole.roughness, abs=1e-9)
    # a sample: every 4th window of 250 points (a cloud 4x the survey's size, in miniature)
    monkeypatch.setattr(features, "SURVEY_POINTS", 15_000)
    monkeypatch.setattr(features, "SURVEY_WINDOW", 250)
    sampled = features.survey_scale(points, plan, config=config, spacing=spacing)
    assert sampled.unit == pytest.approx(whole.unit, rel=0.05)
    assert sampled.roughness == pytest.approx(whole.roughness, abs=0.01)
    # the tiles cut finer are a fine plan of the whole cloud: the same windows, the same figures
    cells = refine_tiles(points, plan, cell_points=250).cells
    fine = plan_tiles(points, tile_points=250)
    assert np.array_equal(cells.starts, fine.starts) and np.array_equal(cells.order, fine.order)
    from_cells = features.survey_scale(points, plan, config=config, spacing=spacing, cells=cells)
    assert (from_cells.unit, from_cells.roughness) == (sampled.unit, sampled.roughness)


def test_the_survey_of_a_cloud_of_mixed_density_measures_what_the_whole_cloud_does():
    """A box of 600 points around a dense one of 5,400 (30 times closer spaced): the sparse
    points' neighbours lie far past a survey window's first halo, and a window that kept it
    measured them short (the unit 4.5 % low, then 7 % of the points' sharpness off)."""
    from mslcore import features
    from mslcore.pipeline import runtime

    rng = np.random.default_rng(0)

    def box_surface(n):
        points, face = rng.random((n, 3)), rng.integers(0, 6, n)
        points[np.arange(n), face % 3] = face >= 3
        return points

    points = np.vstack([box_surface(600), 0.5 + 0.1 * box_surface(5_400)])
    config, _ = runtime(DetectConfig())
    spacing = features.rough_spacing(points)
    plan = plan_tiles(points, tile_points=1_000)
    whole = features.survey_scale(
        points, plan_tiles(points, tile_points=len(points)), config=config, spacing=spacing
    )
    tiled = features.survey_scale(points, plan, config=config, spacing=spacing)
    assert plan.n_tiles >= 6
    assert tiled.unit == pytest.approx(whole.unit, rel=1e-9)
    assert tiled.roughness == pytest.approx(whole.roughness, abs=1e-9)


def test_a_tile_scores_the_same_from_the_cloud_stored_tile_by_tile(nonuniform_part):
    """A worker reads the cloud stored in tile order (each tile a contiguous block of a file),
    with ``keys`` naming the input index of each row: its tile answers equal the in-order ones."""
    from mslcore.model import load_model
    from mslcore.pipeline import Scoring, TilePlan, plan_cloud, score_tile

    points = nonuniform_part.points
    model = load_model()
    config = DetectConfig(tile_points=15_000)
    plan = plan_cloud(points, config=config)
    order = plan.tiles.order
    # as the worker reads it back (worker.tiled.read_plan): rows in tile order, no cells
    stored = plan._replace(tiles=TilePlan(np.arange(len(order)), *plan.tiles[1:]), cells=None)
    # as score_cloud has it: halos sought in cells of the tiles
    plan = plan._replace(cells=refine_tiles(points, plan.tiles, cell_points=256))
    scoring = Scoring(config, model, ("standard",), 0.5)
    for t in (0, plan.tiles.n_tiles - 1):
        direct = score_tile(points, None, plan, t, scoring)
        from_file = score_tile(points[order], None, stored, t, scoring, keys=order)
        assert np.array_equal(direct.point, from_file.point)
        assert np.array_equal(direct.probability["standard"], from_file.probability["standard"])
        assert np.array_equal(direct.edges, from_file.edges)


def test_a_point_far_from_everything_does_not_widen_its_tiles_halo():
    """A stray the outlier test keeps (here: the test is off) depends on points across the
    cloud. Its tile is still described once, with the halo its other points need, and no halo
    grows past HALO_LIMIT times the first: one such point would otherwise pull most of a cloud
    into one tile. The other points' labels stay those of the whole-cloud run."""
    from mslcore.pipeline import Scoring, plan_cloud, runtime, score_tile
    from mslcore.scoring import HALO_LIMIT

    mesh, segments = make_mesh(5)
    part = sample_cloud(mesh, segments, 30_000, sampling="uniform", seed=5).points
    low, high = part.min(axis=0), part.max(axis=0)
    stray = high + 0.3 * (high - low)
    points = np.vstack([part, stray])
    config, model = runtime(DetectConfig(tile_points=8_000, outlier_ratio=None))
    plan = plan_cloud(points, config=config)
    assert plan.tiles.n_tiles >= 4
    home = next(t for t in range(plan.tiles.n_tiles) if len(points) - 1 in plan.tiles.core(t))
    scoring = Scoring(config, model, ("standard",), model.threshold)
    tile = score_tile(points, None, plan, home, scoring)
    assert tile.halo == plan.halo
    assert all(
        score_tile(points, None, plan, t, scoring).halo <= HALO_LIMIT * plan.halo
        for t in range(plan.tiles.n_tiles)
    )
    whole = detect(points, config=DetectConfig(outlier_ratio=None))
    tiled = detect(points, config=DetectConfig(tile_points=8_000, outlier_ratio=None))
    assert tiled.tiles == plan.tiles.n_tiles
    assert np.mean(tiled.labels[:-1] == whole.labels[:-1]) >= 0.999


def test_a_regular_grid_is_detected_in_tiles_as_whole():
    """On a lattice every point's k-th neighbour lies at the same distance, so every point is
    an outlier candidate of the same kind and some tiles have none within their core's reach:
    their halo check has no ball to hold (it once raised on the empty set)."""
    plane = np.stack(np.meshgrid(np.arange(80.0), np.arange(80.0)), -1).reshape(-1, 2)
    points = np.c_[plane, np.zeros(len(plane))]
    tiled = detect(points, config=DetectConfig(tile_points=1_000))
    whole = detect(points)
    assert tiled.tiles >= 6
    assert np.array_equal(tiled.labels, whole.labels)
    assert np.array_equal(tiled.outlier_flags(), whole.outlier_flags())


@pytest.mark.parametrize(
    ("tile_points", "preview", "tiles"), [(100_000, None, 1), (7_000, None, 3), (100_000, 5_000, 1)]
)
def test_a_float32_cloud_is_answered_as_its_float64_copy_bit_for_bit(tile_points, preview, tiles):
    """float32 coordinates stay float32 (half the bytes of the cloud's largest array): every
    step widens the rows it computes with, so the answers, whole, in tiles or previewed, with
    strays, exact copies and input normals, and their curves, are those of the same values in
    float64, to the bit."""
    from mslcore import trace_curves

    mesh, segments = make_mesh(5)
    part = sample_cloud(mesh, segments, 20_000, sampling="uniform", seed=5)
    points = part.points.astype(np.float32)
    low, high = points.min(axis=0), points.max(axis=0)
    strays = low + np.random.default_rng(0).random((30, 3)) * 1.5 * (high - low)
    points = np.vstack([points, strays.astype(np.float32), points[:300]])
    normals = np.vstack([part.normals, np.ones((30, 3)), part.normals[:300]]).astype(np.float32)
    config = DetectConfig(tile_points=tile_points, normals="auto", target_points=preview)
    single = detect(points, normals, config=config)
    double = detect(points.astype(np.float64), normals, config=config)
    assert single.points.dtype == np.float32 and single.tiles == tiles
    assert single.outliers.any() and single.labels.any()
    for field in ("sharpness", "labels", "normals", "outliers"):
        assert np.array_equal(getattr(single, field), getattr(double, field)), field
    curves = [trace_curves(d.points, d).curves for d in (single, double)]
    assert len(curves[0]) == len(curves[1]) > 0
    assert all(np.array_equal(a.points, b.points) for a, b in zip(*curves, strict=True))


def test_a_tile_reports_during_its_descriptions_so_that_a_cancel_stops_it_there(nonuniform_part):
    """A worker's cancel check raises from the tile's ``report``: it is called at every stage
    of the tile's descriptions, in order, not first after them (a dense scan's tile spent
    130 of its 170 s there, so a cancelled job's worker went on for minutes)."""
    from mslcore.model import load_model
    from mslcore.pipeline import Scoring, plan_cloud, score_tile

    config = DetectConfig(tile_points=3_000)
    points = nonuniform_part.points[::5]  # 12k points: a few tiles, fast
    plan = plan_cloud(points, config=config)
    scoring = Scoring(config, load_model(), ("standard",), 0.5)
    calls = []
    score_tile(points, None, plan, 0, scoring, report=calls.append)
    assert calls[0] == 0.0 and calls == sorted(calls) and calls[-1] == 1.0
    assert len([f for f in calls if f < 0.3]) >= 4  # graph, outliers, normals, ... reported

    class Cancelled(Exception):
        pass

    def cancel(_fraction):
        raise Cancelled

    with pytest.raises(Cancelled):
        score_tile(points, None, plan, 0, scoring, report=cancel)
