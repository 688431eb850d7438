"""detect end to end on generated shapes with exact ground truth."""

import numpy as np
import pytest

from mslcore import DetectConfig, InputError, detect
from mslcore.evaluation.metrics import f1_score
from mslcore.outliers import find_outliers
from mslcore.training.synthetic import TEST_SETS, make_cloud
from tests.service_fixtures import generated_part, with_strays

SEED = TEST_SETS["clean"]["seeds"][3]
#: the stages of a detection, in the order they run (progress reports them so)
STAGES = ("outliers", "graph", "normals", "neighbourhoods", "descriptors", "inference", "specks")


@pytest.fixture(scope="module")
def cloud():
    return make_cloud(SEED, n_points=12_000)


@pytest.fixture(scope="module")
def detection(cloud):
    return detect(cloud.points)


def test_detect_finds_the_edges_of_a_generated_part(cloud, detection):
    assert detection.n_points == len(cloud.points)
    assert detection.sharpness.dtype == np.float32
    assert ((detection.sharpness >= 0) & (detection.sharpness <= 1)).all()
    above = detection.sharpness >= detection.threshold
    assert (above | ~detection.labels).all()  # labels: above the threshold, less any specks
    assert 0.9 * above.sum() <= detection.n_sharp  # specks are few
    f1 = f1_score(cloud.labels, detection.labels)
    assert f1 > 0.7, f1
    everything = f1_score(cloud.labels, np.ones(len(cloud.labels), bool))
    assert f1 > 2 * everything
    np.testing.assert_allclose(np.linalg.norm(detection.normals, axis=1), 1.0, atol=1e-4)
    assert detection.tiles == 1 and detection.kept_indices is None  # whole, full resolution
    assert detection.network_points == detection.n_points
    assert set(detection.timings) >= set(STAGES) - {"outliers"}


def test_labels_follow_the_input_order(cloud, detection):
    perm = np.random.default_rng(1).permutation(len(cloud.points))
    shuffled = detect(cloud.points[perm])
    agree = np.mean(shuffled.labels == detection.labels[perm])
    assert agree > 0.97, agree


def test_simplified_clouds_map_back_to_every_input_point(cloud):
    result = detect(cloud.points, config=DetectConfig(target_points=4000))
    assert result.n_points == len(cloud.points)
    assert 3000 < len(result.kept_indices) < 5000
    assert result.network_points == len(result.kept_indices)
    assert f1_score(cloud.labels, result.labels) > 0.5
    # kept points carry their own value; the rest copy a nearby kept point's value
    from scipy.spatial import cKDTree

    kept = result.kept_indices
    _, nearest = cKDTree(cloud.points[kept]).query(cloud.points)
    np.testing.assert_array_equal(result.sharpness, result.sharpness[kept][nearest])


def test_a_preview_larger_than_a_tile_is_answered_for_every_point_its_outliers_tested_once():
    """The preview's kept points are described in tiles; its outliers were tested on the whole
    cloud, and the tiles' own flags (of the kept points alone) replaced them: the result held
    fewer outlier flags than points, and writing it failed."""
    points, stray = with_strays(generated_part(30_000, seed=905_003), 60, seed=2)
    seen = detect(points, config=DetectConfig(target_points=12_000, tile_points=5_000))
    assert seen.tiles > 1 and seen.outliers.shape == (len(points),)
    assert np.array_equal(seen.outliers, find_outliers(points, ratio=DetectConfig().outlier_ratio))
    assert seen.outliers[stray].mean() > 0.9 and not seen.labels[seen.outliers].any()


def test_threshold_and_normals_options(cloud):
    low = detect(cloud.points, config=DetectConfig(threshold=0.2))
    high = detect(cloud.points, config=DetectConfig(threshold=0.9))
    assert low.n_sharp > high.n_sharp
    given = detect(cloud.points, cloud.normals, config=DetectConfig(normals="input"))
    assert f1_score(cloud.labels, given.labels) > 0.7
    pca = detect(cloud.points, config=DetectConfig(normals="pca"))
    assert pca.n_points == len(cloud.points)


def test_specks_of_detections_are_dropped_from_the_labels_not_curves():
    from mslcore.graph import laplace_graph
    from mslcore.pipeline import drop_specks
    from tests.test_din import grid_plane

    points = grid_plane(30, spacing=0.01)  # a 30 x 30 grid, row-major
    adjacency = laplace_graph(points).adjacency
    sharp = np.zeros(len(points), dtype=bool)
    sharp[30 * 10 : 30 * 10 + 25] = True  # a 25-point line along a grid row: a curve
    sharp[[30 * 20 + 5, 30 * 25 + 25, 30 * 25 + 26]] = True  # one lone point, one pair
    kept = drop_specks(adjacency, sharp, 3)
    assert kept[30 * 10 : 30 * 10 + 25].all() and kept.sum() == 25
    np.testing.assert_array_equal(drop_specks(adjacency, sharp, 2), sharp & ~_one(900, 605))
    np.testing.assert_array_equal(drop_specks(adjacency, sharp, 0), sharp)


def _one(n: int, i: int) -> np.ndarray:
    flags = np.zeros(n, dtype=bool)
    flags[i] = True
    return flags


def test_min_feature_points_comes_from_the_card_unless_given(cloud, detection):
    from mslcore.model import load_model

    assert load_model().min_points_for("standard") >= 2  # the shipped card picks one
    assert detection.min_feature_points == load_model().min_points_for("standard")
    every = detect(cloud.points, config=DetectConfig(min_feature_points=0))
    assert every.min_feature_points == 0
    np.testing.assert_array_equal(every.labels, every.sharpness >= every.threshold)
    assert (every.labels | ~detection.labels).all()
    with pytest.raises(ValueError, match="min_feature_points"):
        DetectConfig(min_feature_points=-1)


def test_thin_band_labels_a_smaller_set_inside_the_standard_one(cloud, detection):
    from mslcore.model import load_model

    thin = detect(cloud.points, config=DetectConfig(band="thin"))
    assert thin.threshold == load_model().threshold_for("thin")
    assert 0 < thin.n_sharp < 0.8 * detection.n_sharp, (thin.n_sharp, detection.n_sharp)
    assert np.count_nonzero(thin.labels & detection.labels) >= 0.9 * thin.n_sharp
    # a given threshold applies to the chosen band's probabilities
    strict = detect(cloud.points, config=DetectConfig(band="thin", threshold=0.9))
    np.testing.assert_array_equal(strict.sharpness, thin.sharpness)
    assert strict.threshold == 0.9 and strict.n_sharp < thin.n_sharp


def test_thin_band_of_a_model_without_one_is_an_input_error(cloud):
    from mslcore.model import LoadedModel, MSLNet, load_model
    from mslcore.pipeline import detect as detect_with  # takes a model

    shipped = load_model()
    config = shipped.config
    net = MSLNet(config.scales, len(config.features), n_extra=shipped.nets[0].n_extra)
    standard_only = LoadedModel(net, config, {"name": "standard-only", "threshold": 0.5})
    assert detect_with(cloud.points[:2000], model=standard_only).n_points == 2000
    with pytest.raises(InputError) as info:
        detect_with(cloud.points, config=DetectConfig(band="thin"), model=standard_only)
    assert info.value.code == "no_thin_band" and "\n" not in str(info.value)


def test_progress_reports_stages_in_order_and_can_abort(cloud):
    seen = []
    detect(cloud.points, progress=lambda stage, fraction: seen.append((stage, fraction)))
    stages = list(dict.fromkeys(s for s, _ in seen))
    assert stages == list(STAGES)
    assert all(0.0 <= f <= 1.0 for _, f in seen)
    tiled = []
    config = DetectConfig(tile_points=3_000)
    detect(cloud.points, config=config, progress=lambda s, f: tiled.append((s, f)))
    assert list(dict.fromkeys(s for s, _ in tiled)) == [  # tiles test their own outliers
        "plan",
        "survey",
        "tiles",
        "specks",
    ]
    moves = [f for s, f in tiled if s == "tiles"]
    assert moves == sorted(moves) and moves[-1] == 1.0 and len(set(moves)) >= 2 * 4

    class Stop(Exception):
        pass

    def cancel(stage, fraction):
        if stage == "normals":
            raise Stop

    with pytest.raises(Stop):
        detect(cloud.points, progress=cancel)


@pytest.mark.parametrize(
    ("points", "code"),
    [
        (np.zeros((3, 3)), "too_few_points"),
        (np.full((100, 3), np.nan), "non_finite"),
        (np.ones((100, 3)), "degenerate"),
        (np.outer(np.arange(100.0), [1.0, 2.0, 3.0]) + 5.0, "degenerate"),
        (np.zeros((100, 2)), "bad_shape"),
    ],
)
def test_bad_clouds_raise_one_clear_input_error(points, code):
    with pytest.raises(InputError) as info:
        detect(points)
    assert info.value.code == code
    assert "\n" not in str(info.value)


def test_normals_of_the_wrong_shape_read_as_bad_normals_wherever_they_are_checked(cloud):
    from mslcore.normals import estimate_normals

    wrong = np.ones((len(cloud.points) - 1, 3))
    for call in (
        lambda: detect(cloud.points, normals=wrong),
        lambda: estimate_normals(cloud.points, method="input", normals=wrong),
    ):
        with pytest.raises(InputError) as info:
            call()
        assert info.value.code == "bad_normals"


def test_input_normals_are_required_when_asked_for(cloud):
    with pytest.raises(InputError, match="normals"):
        detect(cloud.points, config=DetectConfig(normals="input"))


@pytest.mark.parametrize("sampling", ["uniform", "blue", "nonuniform"])
def test_estimated_spacing_is_the_nominal_spacing_whatever_the_sampling(sampling):
    from scipy.spatial import cKDTree

    from mslcore.features import estimated_spacing
    from mslcore.training import synthetic as syn

    mesh, segments = syn.make_mesh(SEED)
    cloud = syn.sample_cloud(mesh, segments, 10_000, sampling=sampling, seed=2)
    distances, _ = cKDTree(cloud.points).query(cloud.points, k=24)
    assert estimated_spacing(distances) == pytest.approx(cloud.spacing, rel=0.06)
    # the unit it replaced, the mean neighbour distance, depends on the pattern
    assert distances[:, 1].mean() < 0.95 * cloud.spacing


def test_exact_copies_are_described_once_and_each_answered_as_its_first(cloud, detection):
    """A cloud merged with itself (copies in another order) reads as the cloud alone, where
    described as it is its labels would be noise (BENCHMARKS.md, "Exact copies", in "One walk
    for every scale")."""
    points, n = cloud.points, len(cloud.points)
    twice = detect(np.vstack([points, points[::-1]]))
    for answer in (twice.sharpness, twice.labels, twice.normals):
        half = answer[:n]
        np.testing.assert_array_equal(answer[n:], half[::-1])
    np.testing.assert_array_equal(twice.sharpness[:n], detection.sharpness)
    np.testing.assert_array_equal(twice.labels[:n], detection.labels)
    assert twice.n_points == 2 * n and twice.network_points == 2 * n
    assert twice.n_copies == n and detection.n_copies == 0
    from mslcore.io import detection_summary

    assert detection_summary(twice, include_sharpness=False)["n_copies"] == n
    from mslcore.pipeline import detect_bands

    bands = detect_bands(np.vstack([points, points[::-1]]))
    np.testing.assert_array_equal(bands.probability["standard"][:n], detection.sharpness)
    labels = bands.labels("standard", detection.threshold)
    np.testing.assert_array_equal(labels[n:], labels[:n][::-1])


def test_a_cloud_described_in_place_is_given_back_bit_for_bit(cloud, detection):
    """``detect(in_place=True)`` gathers the distinct points in the caller's array: the same
    answers as from a copy of them, and every row back as it was (``-0.0`` and ``0.0`` kept
    apart, a float32 cloud as float32), also when the run raises inside."""
    points = cloud.points.astype(np.float32)
    points[0, 0] = 0.0
    merged = np.vstack([points, points[::3], points[:5]])  # row 0 thrice
    merged[len(points), 0] = -0.0  # not a copy of row 0 any more
    given = merged.copy()
    answer = detect(merged, in_place=True)
    assert np.array_equal(merged.view(np.uint32), given.view(np.uint32))
    from_copy = detect(given)
    for name in ("sharpness", "labels", "normals"):
        np.testing.assert_array_equal(getattr(answer, name), getattr(from_copy, name))
    assert answer.points is merged and answer.n_copies == len(points[::3]) + 5 - 1

    def cancel(stage, fraction):
        if stage == "descriptors":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        detect(merged, progress=cancel, in_place=True)
    assert np.array_equal(merged.view(np.uint32), given.view(np.uint32))


def test_first_rows_puts_every_row_back_from_wherever_it_stopped(tmp_path, monkeypatch):
    """A chunk at a time (chunks of 7 rows here): gathered whole, or interrupted after any
    chunk, the array is given back bit for bit; a read-only array or a memory map (which
    would write its file) is copied and left alone."""
    from mslcore import duplicates
    from mslcore.duplicates import find_copies, first_rows

    monkeypatch.setattr(duplicates, "_CHUNK", 7)
    rng = np.random.default_rng(1)
    spots = rng.random((40, 3))
    points = spots[rng.integers(0, 40, 100)]  # every row a copy of one of 40
    copies = find_copies(points)
    given = points.copy()
    with first_rows(points, copies, in_place=True) as distinct:
        assert np.shares_memory(distinct, points)
        np.testing.assert_array_equal(distinct, given[copies.firsts])
    np.testing.assert_array_equal(points, given)
    copy_rows, calls = duplicates._copy_rows, []

    def fails_at(n):
        def copy_rows(*args):
            calls.append(1)
            if len(calls) == n:
                raise MemoryError
            copy_rows_(*args)

        return copy_rows

    copy_rows_ = copy_rows
    for n in range(1, 7):  # the gathering takes 6 chunks: stopped in each
        calls.clear()
        monkeypatch.setattr(duplicates, "_copy_rows", fails_at(n))
        with pytest.raises(MemoryError), first_rows(points, copies, in_place=True):
            pass
        np.testing.assert_array_equal(points, given)
    monkeypatch.setattr(duplicates, "_copy_rows", copy_rows)
    with pytest.raises(MemoryError), first_rows(points, copies, in_place=True):
        raise MemoryError  # or after it, in the block
    np.testing.assert_array_equal(points, given)
    frozen = given.copy()
    frozen.setflags(write=False)
    np.save(tmp_path / "cloud.npy", given)
    mapped = np.load(tmp_path / "cloud.npy", mmap_mode="r+")
    for array in (frozen, mapped, np.asfortranarray(given)):
        with first_rows(array, copies, in_place=True) as distinct:
            assert not np.shares_memory(distinct, array)
            np.testing.assert_array_equal(distinct, given[copies.firsts])
    np.testing.assert_array_equal(np.load(tmp_path / "cloud.npy"), given)


def test_a_cloud_of_few_distinct_points_is_refused_with_its_copies_counted():
    """1,200 points at 30 locations: the reason names the distinct points and the copies (it
    read "got 30" of a 1,200-point cloud), whole or in tiles."""
    spots = np.random.default_rng(0).random((30, 3))
    points = np.repeat(spots, 40, axis=0)
    for config in (None, DetectConfig(tile_points=1_000)):
        with pytest.raises(InputError, match="got 30: the other 1170 are exact copies") as error:
            detect(points, config=config)
        assert error.value.code == "too_few_points"


def test_find_copies_finds_every_copy_and_the_first_of_each():
    from mslcore.duplicates import find_copies

    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(*[np.arange(40.0) * 0.5] * 3), axis=-1).reshape(-1, 3)
    assert find_copies(grid) is None  # equal coordinates, distinct rows
    picks = rng.integers(0, len(grid), 500)
    merged = np.vstack([grid, grid[picks], grid[picks[:7]]])
    copies = find_copies(merged)
    np.testing.assert_array_equal(merged[copies.firsts[copies.of]], merged)
    _, first = np.unique(merged, axis=0, return_index=True)
    np.testing.assert_array_equal(copies.firsts, np.sort(first))
    np.testing.assert_array_equal(copies.firsts, np.arange(len(grid)))


def test_a_far_sparse_group_leaves_the_spacing_unit_alone():
    """Eight points spread over a box as large as the part, 1,000 sizes off (a group the
    outlier test would keep as a surface, under 0.1 % of the points): with the plain mean
    area they would own about half the cloud's area."""
    from scipy.spatial import cKDTree

    from mslcore.features import estimated_spacing
    from mslcore.training import synthetic as syn

    mesh, segments = syn.make_mesh(SEED)
    part = syn.sample_cloud(mesh, segments, 10_000, sampling="uniform", seed=2).points
    size = float(np.ptp(part, axis=0).max())
    far = 1_000 * size + np.random.default_rng(0).random((8, 3)) * size
    alone, with_far = (
        estimated_spacing(cKDTree(cloud).query(cloud, k=24)[0])
        for cloud in (part, np.vstack([part, far]))
    )
    assert with_far == pytest.approx(alone, rel=0.01)


def test_roughness_reads_the_noise_level(cloud):
    from mslcore.pipeline import compute_features

    rng = np.random.default_rng(1)
    levels = []
    for noise in (0.0, 0.0012, 0.003):
        points = cloud.clean_points + noise * rng.standard_normal(cloud.points.shape)
        levels.append(compute_features(points, config=DetectConfig(roughness=True)).roughness)
    clean, mild, strong = levels
    assert clean < 0.5 * mild and 1.5 * mild < strong, levels
    # on so few points the estimate is not trusted: a sparse cloud reads clean
    sparse = compute_features(points[:3000], config=DetectConfig(roughness=True))
    assert sparse.roughness == 0.0


def test_descriptor_rows_carry_both_edge_fits_after_the_eigenvalues(cloud):
    from mslcore.edgefit import edge_fit
    from mslcore.pipeline import compute_features

    config = DetectConfig(scales=(40, 64))
    features = compute_features(cloud.points, config=config)
    rows = features.describe(slice(10, 20))
    assert config.extra_width == 2 + 6 + 1
    column = 40 * len(config.features) + 2  # past scale 40's neighbour values and eigenvalues
    for normals in (features.normals, features.smooth_normals):
        fit = edge_fit(features.points, normals, features.neighbourhoods[0], unit=features.unit)
        np.testing.assert_allclose(rows[:, column : column + 3], fit[10:20], rtol=1e-6, atol=1e-7)
        column += 3
    assert (rows[:, column] == features.roughness).all()
    without = DetectConfig(scales=(40, 64), edge_fit=False)
    assert compute_features(cloud.points, config=without).width == features.width - 2 * 6


def test_features_from_a_frame_equal_their_own_and_free_its_knn(cloud):
    from mslcore.features import cloud_frame
    from mslcore.pipeline import compute_features

    config = DetectConfig()
    own = compute_features(cloud.points, config=config)
    frame = cloud_frame(cloud.points, config=config, k=33)  # wider, as the outlier test asks
    given = compute_features(cloud.points, config=config, frame=frame)
    assert frame.knn == []  # freed before the neighbourhoods, though the caller holds the frame
    np.testing.assert_array_equal(given.order, own.order)
    np.testing.assert_array_equal(given.normals, own.normals)
    for a, b in zip(given.neighbourhoods, own.neighbourhoods):
        np.testing.assert_array_equal(a.indices, b.indices)
    np.testing.assert_array_equal(given.describe(slice(0, 50)), own.describe(slice(0, 50)))
    with pytest.raises(ValueError, match="read already"):
        compute_features(cloud.points, config=config, frame=frame)


def test_the_features_of_the_points_left_after_the_outliers_reuse_the_clouds_knn(cloud):
    """The whole cloud's frame, less points taken out after its query (a far stray, and points
    on the surface that others had as neighbours), describes the other points exactly as a
    frame of their own would (their rows may come in another order)."""
    from mslcore.features import cloud_frame, subset_frame
    from mslcore.pipeline import compute_features

    config = DetectConfig()
    stray = cloud.points.max(axis=0) + 0.2 * np.ptp(cloud.points, axis=0)
    points = np.vstack([cloud.points, stray])
    gone = np.random.default_rng(2).choice(len(cloud.points), 300, replace=False)
    kept = np.setdiff1d(np.arange(len(cloud.points)), gone)
    frame = subset_frame(
        cloud_frame(points, config=config, k=33), kept, points[kept], config=config
    )
    given = compute_features(points[kept], config=config, frame=frame)
    own = compute_features(points[kept], config=config)
    row = np.empty(len(kept), dtype=np.int64)
    row[own.order] = np.arange(len(kept))
    rows = row[given.order]  # each of the given rows' row in the own frame
    np.testing.assert_array_equal(given.points, own.points[rows])
    np.testing.assert_array_equal(given.normals, own.normals[rows])
    for a, b in zip(given.neighbourhoods, own.neighbourhoods):  # the same points, by name
        np.testing.assert_array_equal(given.order[a.indices], own.order[b.indices[rows]])
    np.testing.assert_array_equal(given.describe(slice(0, 50)), own.describe(rows[:50]))


def test_detect_bands_gives_each_heads_probabilities_of_detect_in_one_pass(cloud, detection):
    from mslcore.pipeline import detect_bands

    bands = detect_bands(cloud.points)
    assert set(bands.probability) == {"standard", "thin"}
    np.testing.assert_array_equal(bands.probability["standard"], detection.sharpness)
    np.testing.assert_array_equal(bands.labels("standard", detection.threshold), detection.labels)
    thin = detect(cloud.points, config=DetectConfig(band="thin"))
    np.testing.assert_array_equal(bands.probability["thin"], thin.sharpness)
    np.testing.assert_array_equal(bands.labels("thin", thin.threshold), thin.labels)
