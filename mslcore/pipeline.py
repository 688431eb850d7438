"""The one pipeline: outliers -> [simplify] -> tiles -> graph -> normals -> neighbourhoods
-> descriptors -> network -> specks, at the cloud's own resolution and in memory bounded by the
tile size.

``detect`` is shared by the CLI, the worker, evaluation and tests; training describes clouds
with the same ``compute_features``, so training and inference cannot drift apart.

Stray points (``mslcore.outliers``) are flagged on the whole cloud first and left out of
everything after: the network describes the other points, and the outliers are put back last,
never sharp. A preview of a cloud far larger than it tests them tile by tile and is made of a
copy of the other points by cubes (``mslcore.thinning``), in a working set bounded as the
tiles' is.

A cloud of at most ``DetectConfig.tile_points`` points is described whole, a larger one in
k-d tiles with checked halos (``mslcore.scoring``). A whole cloud's outlier test reads the
k-NN that its features query anyway (``features.cloud_frame``), and the other points' k-NN
is that query's less the outliers (``features.subset_frame``): nothing is queried twice, and
the other points are described as a cloud without the outliers would be.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from mslcore.config import FEATURE_FIELDS, DetectConfig
from mslcore.duplicates import find_copies, first_rows
from mslcore.errors import ErrorCode, InputError
from mslcore.features import (
    CloudScale,
    Features,
    Frame,
    Progress,
    _Stages,
    cloud_frame,
    compute_features,
    core_reach,
    rough_spacing,
    subset_frame,
    survey_scale,
)
from mslcore.io import validate_points
from mslcore.noise import NoiseScale, TooNoisy, check_noise, noise_scale
from mslcore.normals import has_zero_normals
from mslcore.outliers import OUTLIER_CONTEXT, find_outliers, outliers_from_knn
from mslcore.result import Detection
from mslcore.scoring import (
    CHUNK_ROWS,
    HALO_GROWTH,
    HALO_SPACINGS,
    HALO_TRIES,
    CloudPlan,
    CloudScores,
    ScoreAssembly,
    Scoring,
    TileScores,
    _score_rows,
    plan_cloud,
    score_cloud,
    score_tile,
    sharp_edges,
    tile_outliers,
)
from mslcore.simplify import simplify
from mslcore.thinning import THIN_RATIO, preview_copy, spread_nearest
from mslcore.tiles import TilePlan, index_type, plan_tiles, tile_region

__all__ = [
    "CHUNK_ROWS",
    "HALO_GROWTH",
    "HALO_SPACINGS",
    "HALO_TRIES",
    "CloudPlan",
    "CloudScale",
    "CloudScores",
    "Detection",
    "Features",
    "ScoreAssembly",
    "Scoring",
    "TilePlan",
    "TileScores",
    "compute_features",
    "core_reach",
    "detect",
    "detect_bands",
    "detect_file",
    "plan_cloud",
    "plan_tiles",
    "rough_spacing",
    "scoring_for",
    "score_cloud",
    "score_tile",
    "sharp_edges",
    "survey_scale",
    "tile_region",
]

#: share of a detection's time per stage, for an overall progress fraction (measured at 100k
#: points whole and at 1M in tiles, BENCHMARKS.md "Speed, 2026-12-15"); "tiles" reports tiles
#: done / total.
STAGE_SHARES = {
    "read": 0.02,
    "noise": 0.01,  # only a cloud too noisy for its density (``mslcore.noise``)
    "outliers": 0.12,  # a whole cloud's includes the k-NN query its graph reuses
    "simplify": 0.03,
    "plan": 0.01,
    "survey": 0.08,
    "graph": 0.05,
    "normals": 0.07,
    "neighbourhoods": 0.10,
    "descriptors": 0.58,
    "inference": 0.01,
    "tiles": 0.73,
    "specks": 0.01,
    "map_back": 0.01,
    "write": 0.03,
}
STAGES = tuple(STAGE_SHARES)


class OverallProgress:
    """Turns ``progress(stage, fraction of that stage)`` reports into one overall fraction of
    a job, by ``STAGE_SHARES`` (each stage counts as done once the next one reports)."""

    def __init__(self) -> None:
        self.stage: str | None = None
        self.done = 0.0

    def __call__(self, stage: str, fraction: float) -> float:
        if stage != self.stage:
            if self.stage is not None:
                self.done += STAGE_SHARES.get(self.stage, 0.0)
            self.stage = stage
        share = STAGE_SHARES.get(stage, 0.0) * max(0.0, min(1.0, fraction))
        return min(0.99, self.done + share)


def edge_group_sizes(sharp: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Per point, the size of its connected group of detections over the graph edges ``edges``
    (2, e), which must hold every edge leaving a sharp point (``sharp_edges``); 0 where
    ``sharp`` is False. Tiles' edges are simply concatenated, so groups join across tiles."""
    sharp = np.asarray(sharp, dtype=bool)
    sizes = np.zeros(len(sharp), dtype=index_type(len(sharp)))  # no group outgrows the cloud
    if sharp.any():
        index = np.flatnonzero(sharp)
        inside = sharp[edges[0]] & sharp[edges[1]]
        start = np.searchsorted(index, edges[0][inside])
        end = np.searchsorted(index, edges[1][inside])
        graph = sp.coo_matrix(
            (np.ones(len(start), dtype=np.int8), (start, end)), shape=(len(index), len(index))
        )
        _, component = connected_components(graph.tocsr(), directed=False)
        sizes[index] = np.bincount(component)[component]
    return sizes


def speck_free(sharp: np.ndarray, edges: np.ndarray, min_points: int) -> np.ndarray:
    """``sharp`` without its connected groups (over the graph edges ``edges``, see
    ``edge_group_sizes``) of fewer than ``min_points`` points: a sharp edge is a curve, and a
    lone detection or two on a smooth surface is noise, not a feature (it would make an
    edge-free part read as having one)."""
    if min_points <= 1:
        return np.asarray(sharp, dtype=bool)
    return edge_group_sizes(sharp, edges) >= min_points


def group_sizes(adjacency, sharp: np.ndarray) -> np.ndarray:
    """``edge_group_sizes`` over a whole graph ``adjacency``."""
    sharp = np.asarray(sharp, dtype=bool)
    return edge_group_sizes(sharp, sharp_edges(adjacency, np.flatnonzero(sharp)))


def drop_specks(adjacency, sharp: np.ndarray, min_points: int) -> np.ndarray:
    """``speck_free`` over a whole graph ``adjacency``."""
    sharp = np.asarray(sharp, dtype=bool)
    return speck_free(sharp, sharp_edges(adjacency, np.flatnonzero(sharp)), min_points)


class BandScores:
    """Each band's probability per input point from one pass (``detect_bands``), and the labels
    ``detect`` would give at any threshold and speck size."""

    def __init__(self, rows: dict[str, np.ndarray], row: np.ndarray, adjacency, min_points: dict):
        # row: each input point's row, -1 for an outlier (probability 0, never sharp)
        self._rows, self._row, self._adjacency = rows, row, adjacency
        self.min_points = min_points  # band -> the model's (or the config's) speck size
        self.probability = {band: self._per_point(p) for band, p in rows.items()}

    def _per_point(self, values: np.ndarray) -> np.ndarray:
        out = np.zeros(len(self._row), dtype=values.dtype)
        seen = self._row >= 0
        out[seen] = values[self._row[seen]]
        return out

    def labels(self, band: str, threshold: float, min_points: int | None = None) -> np.ndarray:
        size = self.min_points[band] if min_points is None else min_points
        return self._per_point(drop_specks(self._adjacency, self._rows[band] >= threshold, size))

    def for_copies(self, of: np.ndarray) -> BandScores:
        """These scores of the distinct points given to every point: point i reads the row of
        distinct point ``of[i]`` (``duplicates.Copies``)."""
        return BandScores(self._rows, self._row[of], self._adjacency, self.min_points)

    def group_sizes(self, band: str, threshold: float) -> np.ndarray:
        """Per input point, the size of its group of detections at ``threshold`` (0: none):
        the labels at any speck size m are ``sizes >= max(m, 1)``, from one pass."""
        return self._per_point(group_sizes(self._adjacency, self._rows[band] >= threshold))


def prepare(points, normals, config, model):
    """Validated inputs, the model, and the runtime config with the model's feature fields
    (what ``detect`` starts with); ``normals`` None where "auto" finds some of them of zero
    length (``mslcore.normals.has_zero_normals``): they are estimated instead."""
    config = config or DetectConfig()
    points = validate_points(points)
    if normals is not None:
        normals = np.asarray(normals)
        if normals.dtype not in (np.float32, np.float64):  # float32 stays: widened per tile
            normals = normals.astype(np.float64)
        if normals.shape != points.shape:
            raise InputError(
                f"normals must match points {points.shape}, got {normals.shape}",
                ErrorCode.BAD_NORMALS,
            )
    if normals is not None and config.normals == "auto" and has_zero_normals(normals):
        # exporters write 0 0 0 where a point has no normal (a cloud that never had any):
        # such normals are none to use, so "auto" estimates them, as for a cloud without
        # normals, where it refused the file ("normals have zero length")
        normals = None
    if config.normals == "input" and normals is None:
        raise InputError(
            "normals='input' needs normals in the input; use --normals robust or pca",
            ErrorCode.MISSING_NORMALS,
        )
    config, model = runtime(config, model)
    return points, normals, config, model


def runtime(config: DetectConfig | None, model=None):
    """(config with the model's feature fields, the model): what every tile of a cloud runs
    with, in this process or in another one."""
    from mslcore.model import load_model  # torch loads here, not at import

    config = config or DetectConfig()
    model = model or load_model(config.model_path, config.device)
    config = config.with_(**{f: getattr(model.config, f) for f in FEATURE_FIELDS})
    try:
        model.require(config.band)
    except ValueError as exc:
        raise InputError(str(exc), ErrorCode.NO_THIN_BAND) from None
    return config, model


def screen_outliers(points: np.ndarray, config: DetectConfig, stages=None) -> np.ndarray | None:
    """The (n,) bool outlier flags of the whole cloud (``DetectConfig.outlier_ratio``), or
    None when they are not looked for."""
    if config.outlier_ratio is None:
        return None
    stages = stages or _Stages(None)
    stages.begin("outliers")
    outliers = find_outliers(points, ratio=config.outlier_ratio)
    stages.end()
    return outliers


def screen_whole(
    points: np.ndarray, config: DetectConfig, stages=None, *, whole: bool
) -> tuple[np.ndarray | None, Frame | None]:
    """``screen_outliers``, and the ``Frame`` the features of ``points`` can start from.

    With ``whole`` (the cloud will be described whole, no preview) the test reads the k-NN of
    ``features.cloud_frame``, widened to the test's OUTLIER_CONTEXT + 1 neighbours (its time
    counts as "outliers"), and the frame of the points not flagged is returned, their k-NN read
    from the same query (``features.subset_frame``), so the features reuse it (their "graph"
    stage is then the graph alone); None when too few points are left to describe. Otherwise
    ``screen_outliers``, and no frame.
    """
    if config.outlier_ratio is None or not whole:
        return screen_outliers(points, config, stages), None
    stages = stages or _Stages(None)
    stages.begin("outliers")
    frame = cloud_frame(points, config=config, k=OUTLIER_CONTEXT + 1)
    outliers = np.zeros(len(points), dtype=bool)
    outliers[frame.order] = outliers_from_knn(frame.points, *frame.knn, ratio=config.outlier_ratio)
    if outliers.any():
        kept = np.flatnonzero(~outliers)
        enough = len(kept) > max(config.scales)
        frame = subset_frame(frame, kept, points[kept], config=config) if enough else None
    stages.end()
    return outliers, frame


@contextmanager
def distinct_points(
    points: np.ndarray, normals: np.ndarray | None, config: DetectConfig, *, in_place=False
):
    """For a ``with`` block, (points, normals, copies): the points at distinct locations, their
    first copies' rows in input order (``duplicates.find_copies``), and the ``Copies``; the
    arrays themselves and None when every point is distinct. ``in_place``: the distinct points
    are gathered in ``points`` itself and put back when the block ends
    (``duplicates.first_rows``). Raises ``InputError``: too_few_points when too few of them
    are distinct for the largest neighbourhood of ``config``; too_large when the copies' maps
    leave the run more memory than this machine has (``check_memory_for``)."""
    copies = find_copies(points)
    if copies is None:
        yield points, normals, None
        return
    check_memory_for(len(points), config, copies=True, float64=points.dtype == np.float64)
    if len(copies.firsts) <= max(config.scales):
        raise InputError(
            f"need more than {max(config.scales)} distinct points (the largest neighbourhood), "
            f"got {len(copies.firsts)}: the other {len(points) - len(copies.firsts)} are exact "
            "copies of them",
            ErrorCode.TOO_FEW_POINTS,
        )
    with first_rows(points, copies, in_place=in_place) as distinct:
        yield distinct, None if normals is None else normals[copies.firsts], copies


def inliers_of(outliers: np.ndarray | None) -> np.ndarray | None:
    """The indices of the points the network describes; None when that is every point."""
    if outliers is None or not outliers.any():
        return None
    return np.flatnonzero(~outliers)


def detect(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    config: DetectConfig | None = None,
    progress: Progress | None = None,
    model=None,
    *,
    in_place: bool = False,
    noise: NoiseScale | None = None,
) -> Detection:
    """Probability and label of lying on a sharp edge, for every input point in input order.

    points : (n, 3) float; normals : optional (n, 3), used when ``config.normals`` is "input"
        or "auto".
    config : runtime settings (band, threshold, normals method, tile size, preview size,
        device); the feature settings (scales, neighbourhood, serialization, features) come
        from the model.
    progress : called as progress(stage, fraction of that stage), stages from ``STAGES``; an
        exception it raises aborts the run (the worker cancels jobs that way).
    model : a ``LoadedModel``; the shipped default (or ``config.model_path``) when None.
    in_place : for a caller that owns ``points`` (nothing else reads them while this runs): a
        cloud with exact copies is described from its distinct points gathered in ``points``
        itself, which holds every row again, bit for bit, when this returns or raises
        (``duplicates.first_rows``), rather than from a copy of them (12 bytes a float32 point).
    noise : the ``NoiseScale`` of the cloud's distinct points, where the caller has found it
        too noisy already (``worker.tiled``): it is seen that much coarser at once.

    At full resolution (``config.target_points`` None, the default) every point is answered
    where it lies (by the network, or 0 where its neighbourhood is flat: ``mslcore.flatness``);
    with ``target_points`` the cloud is first simplified to about that many points (a quick
    preview) and each point takes its nearest kept point's answer. Exact copies of a point are
    described once and take its answer (``mslcore.duplicates``); a cloud found to hold some is
    refused ("too_large") where their maps leave it more memory than is left
    (``mslcore.memory``). A cloud whose noise spans more than its density allows (its
    roughness, ``mslcore.noise``) is seen as a preview as coarse as its noise needs, before the
    network runs, unless ``config.coarsen_noisy`` is off; ``Detection.noise`` says so.
    """
    points, normals, config, model = prepare(points, normals, config, model)
    with distinct_points(points, normals, config, in_place=in_place) as found:
        distinct, distinct_normals, copies = found
        if copies is not None:  # the distinct points described, every copy given its answer
            answer = detect(distinct, distinct_normals, config, progress, model)
    if copies is not None:
        return answer.for_copies(points, copies.firsts, copies.of)
    stages, plan = _Stages(progress), None
    if noise is None:
        try:
            return _detect_distinct(points, normals, config, model, stages)
        except TooNoisy as noisy:
            stages.begin("noise")
            noise = noise_scale(points, roughness=noisy.roughness, seed=config.seed)
            plan = noisy.plan
    if noise is not None:  # its preview holds more a point than the tiles it was checked for
        check_memory_for(len(points), config, float64=points.dtype == np.float64, noise=noise)
    seen = seen_for(config, noise)
    detection = _detect_distinct(points, normals, seen, model, stages, plan=plan)
    detection.noise = noise
    return detection


def seen_for(config: DetectConfig, noise: NoiseScale | None) -> DetectConfig:
    """The config of a cloud ``check_noise`` found rough: a preview at ``noise.target_points``,
    or with ``noise`` None (the roughness is the surface's: ``noise_scale``) as it lies."""
    if noise is None:
        return config.with_(coarsen_noisy=False)
    return config.with_(target_points=noise.target_points)


def _detect_distinct(
    points, normals, config: DetectConfig, model, stages: _Stages, *, plan: CloudPlan | None = None
) -> Detection:
    """``detect`` of distinct points; raises ``TooNoisy`` (``noise.check_noise``). ``plan``:
    the cloud's tiles and survey where it has them, for a preview's outlier test."""
    full = _preview_free(len(points), config)
    if not full and len(points) > THIN_RATIO * config.target_points:
        return _preview_of_copy(points, normals, config, model, stages, plan)
    scoring = scoring_for(config, model)
    if full and len(points) > config.tile_points:  # in tiles, each testing its own outliers
        outliers, frame = None, None
    else:
        whole = full and len(points) <= config.tile_points
        outliers, frame = screen_whole(points, config, stages, whole=whole)
    cloud, cloud_normals = _subset(points, normals, inliers_of(outliers))
    seen, seen_normals, kept = _preview(cloud, cloud_normals, config, stages)
    if len(seen) <= max(config.scales):
        why = " after the preview's simplification" if kept is not None else ""
        if len(cloud) < len(points):
            why += f" and {len(points) - len(cloud)} outliers (see outlier_ratio)"
        raise InputError(
            f"need more than {max(config.scales)} points (the largest neighbourhood), got "
            f"{len(seen)}{why}",
            ErrorCode.TOO_FEW_POINTS,
        )
    if kept is not None and len(seen) > config.tile_points:  # tested whole already: not again
        scoring = scoring._replace(config=config.with_(outlier_ratio=None))
    scores = score_cloud(seen, seen_normals, scoring, stages=stages, frame=frame)
    return finish_detection(points, scores, scoring, kept=kept, outliers=outliers, stages=stages)


def finish_detection(
    points, scores: CloudScores, scoring: Scoring, *, kept=None, outliers=None, stages=None
) -> Detection:
    """The ``Detection`` of ``points`` from their ``scores`` (of the points other than
    ``outliers``, or of all of them with the tiles' own flags, ``scores.outliers``): labels at
    ``scoring.threshold`` less specks (groups joined across tiles), mapped back to every input
    point after a preview, outliers put back never sharp."""
    config, model, threshold = scoring.config, scoring.model, scoring.threshold
    stages = stages or _Stages(None)
    min_points = _min_points(config, model)
    stages.begin("specks")
    sharpness = scores.probability[config.band]
    sharp = speck_free(sharpness >= threshold, scores.edges, min_points)
    out_normals = scores.normals
    kept_indices = None if kept is None else kept.indices
    if kept is not None:
        stages.begin("map_back")
        representative = kept.representative
        sharpness, sharp = sharpness[representative], sharp[representative]
        out_normals = out_normals[representative]
    inliers = inliers_of(outliers)
    if inliers is not None:
        stages.begin("map_back")
        sharpness, sharp, out_normals = (
            _scatter(values, inliers, len(points)) for values in (sharpness, sharp, out_normals)
        )
        kept_indices = None if kept_indices is None else inliers[kept_indices]
    if scores.outliers is not None:
        outliers = scores.outliers
    stages.end()
    return Detection(
        points=points,
        normals=out_normals,
        sharpness=sharpness,
        labels=sharp,
        threshold=float(threshold),
        band=config.band,
        min_feature_points=min_points,
        model=model.info,
        kept_indices=kept_indices,
        tiles=scores.n_tiles,
        spacing=float(scores.unit),
        outliers=outliers,
        timings=stages.timings,
    )


def _preview_of_copy(points, normals, config: DetectConfig, model, stages: _Stages, plan):
    """The preview of a cloud far larger than it (``mslcore.thinning``), in a working set
    bounded by the tile size: the cloud's outliers (whole up to ``config.tile_points`` points,
    else tile by tile, ``scoring.tile_outliers``), a copy of the other points by cubes, the
    copy's preview, and every point given its nearest kept point's answer, outliers 0."""
    outliers = _outliers_of(points, config, stages, plan)
    stages.begin("simplify")
    rows = preview_copy(points, config.target_points, seed=config.seed, leave_out=outliers)
    copy_normals = None if normals is None else normals[rows]
    seen = _detect_distinct(
        points[rows], copy_normals, config.with_(outlier_ratio=None), model, stages
    )
    stages.begin("map_back")
    kept = np.arange(len(rows)) if seen.kept_indices is None else seen.kept_indices
    sharpness, labels, out_normals = spread_nearest(
        points, seen.points[kept], [seen.sharpness[kept], seen.labels[kept], seen.normals[kept]]
    )
    if outliers is not None:
        sharpness[outliers], labels[outliers], out_normals[outliers] = 0.0, False, 0.0
    stages.end()
    return replace(
        seen,
        points=points,
        normals=out_normals,
        sharpness=sharpness,
        labels=labels,
        outliers=outliers,
        kept_indices=rows[kept],
        timings=stages.timings,
    )


def _outliers_of(points, config: DetectConfig, stages: _Stages, plan) -> np.ndarray | None:
    """The (n,) outlier flags of ``points`` (None when not looked for): the whole cloud's test
    up to ``config.tile_points`` points, else each tile's of ``plan`` (None: the cloud's
    ``plan_cloud``)."""
    if config.outlier_ratio is None or len(points) <= config.tile_points:
        return screen_outliers(points, config, stages)
    if plan is None:  # a preview: never TooNoisy
        plan = plan_cloud(points, config=config, stages=stages)
    stages.begin("outliers")
    outliers = np.zeros(len(points), dtype=bool)
    for t in range(plan.tiles.n_tiles):
        outliers[tile_outliers(points, plan, t, config)] = True
        stages.report((t + 1) / plan.tiles.n_tiles)
    return outliers


def _subset(points, normals, rows):
    """The points (and normals) at ``rows``; the arrays themselves when ``rows`` is None."""
    if rows is None:
        return points, normals
    return points[rows], None if normals is None else normals[rows]


def _scatter(values: np.ndarray, rows: np.ndarray, n: int) -> np.ndarray:
    """``values`` of ``rows`` into an array of ``n`` entries, zero (False) elsewhere."""
    out = np.zeros((n, *values.shape[1:]), dtype=values.dtype)
    out[rows] = values
    return out


def detect_bands(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    config: DetectConfig | None = None,
    model=None,
) -> BandScores:
    """Every band's probability per input point ("standard", and "thin" when the model has
    it) from one pass, and their labels at any threshold: the heads share the descriptors and
    the network, so scoring both outputs (``mslnet eval``) costs one detection, not two. The
    cloud is described whole (evaluation clouds are small; labels at any threshold need the
    whole graph) at full resolution unless ``config.target_points`` asks for a preview, which
    simplifies the whole cloud (``detect`` makes a preview of a cloud more than THIN_RATIO
    times its size of a copy by cubes instead, ``mslcore.thinning``: its labels may differ)."""
    points, normals, config, model = prepare(points, normals, config, model)
    with distinct_points(points, normals, config) as (distinct, distinct_normals, copies):
        if copies is not None:  # as in ``detect``: each copy read at its first copy's row
            return detect_bands(distinct, distinct_normals, config, model).for_copies(copies.of)
    try:
        return _band_scores(points, normals, config, model)
    except TooNoisy as noisy:  # seen coarser, as ``detect`` sees it
        noise = noise_scale(points, roughness=noisy.roughness, seed=config.seed)
        return _band_scores(points, normals, seen_for(config, noise), model)


def _band_scores(points, normals, config: DetectConfig, model) -> BandScores:
    """``detect_bands`` of distinct points; raises ``TooNoisy`` (``noise.check_noise``)."""
    bands = ("standard", "thin") if model.has_thin else ("standard",)
    outliers, frame = screen_whole(points, config, whole=_preview_free(len(points), config))
    inliers = inliers_of(outliers)
    cloud, cloud_normals = _subset(points, normals, inliers)
    cloud, cloud_normals, kept = _preview(cloud, cloud_normals, config, _Stages(None))
    representative = np.arange(len(cloud)) if kept is None else kept.representative
    features = compute_features(cloud, cloud_normals, config=config, frame=frame)
    check_noise(features.roughness, len(cloud), config)
    rows, _ = _score_rows(features, model, bands, lambda fraction: None)
    row = np.empty(len(cloud), dtype=np.int64)
    row[features.order] = np.arange(len(cloud))
    row = row[representative]
    if inliers is not None:
        row = _scatter(row + 1, inliers, len(points)) - 1  # -1: an outlier
    sizes = {band: _min_points(config.with_(band=band), model) for band in bands}
    return BandScores(rows, row, features.adjacency, sizes)


def _preview_free(n: int, config: DetectConfig) -> bool:
    """Whether a cloud of ``n`` points is seen as it is (no preview's simplification)."""
    return config.target_points is None or n <= config.target_points


def _preview(points, normals, config: DetectConfig, stages: _Stages):
    """The points (and normals) the network sees, and the ``Simplification`` behind them: the
    cloud itself and None at full resolution, else its preview's kept points."""
    if _preview_free(len(points), config):
        return points, normals, None
    stages.begin("simplify")
    kept = simplify(points, target_points=config.target_points, seed=config.seed)
    return points[kept.indices], None if normals is None else normals[kept.indices], kept


def scoring_for(config: DetectConfig, model) -> Scoring:
    """How ``detect`` scores a cloud: the config's band, at its threshold (the config's own,
    else the model card's for that band)."""
    threshold = model.threshold_for(config.band) if config.threshold is None else config.threshold
    return Scoring(config, model, (config.band,), threshold)


def _min_points(config: DetectConfig, model) -> int:
    """The speck size of the config's band: its own, else the model card's."""
    if config.min_feature_points is not None:
        return config.min_feature_points
    return model.min_points_for(config.band)


def check_memory_for(
    n_points: int,
    config: DetectConfig,
    *,
    copies: bool = False,
    float64: bool = False,
    noise: NoiseScale | None = None,
) -> None:
    """Refuse ("too_large") a cloud of ``n_points`` that this machine has not the memory to
    detect with ``config`` (``mslcore.memory``), before it is read (``float64``: its
    coordinates will be, ``io.inspect_cloud``) and again once it is found to hold ``copies``,
    or too noisy (``noise``: seen that much coarser): a preview simplifies the cloud (or a copy
    of it by cubes) and describes its kept points whole, a full-resolution run its tiles."""
    from mslcore.memory import check_memory

    tile, preview = config.tile_points, config.target_points
    if noise is None:
        check_memory(n_points, tile, copies=copies, float64=float64, preview=preview)
        return
    check_memory(
        n_points,
        tile,
        float64=float64,
        preview=noise.target_points,
        what=f"seeing these {n_points} points {noise.factor} times coarser for their noise",
        instead="--no-coarsen-noisy (coarsen_noisy=false) describes them as they lie, in less "
        "memory but with their edges lost in the noise; or run it on a larger machine",
    )


def detect_file(
    input_path: str | Path,
    output_path: str | Path | None = None,
    *,
    output_format: str | None = None,
    config: DetectConfig | None = None,
    progress: Progress | None = None,
    model=None,
    mesh_sampling: str = "vertices",
    ascii: bool = False,
    viewer: str | None = None,
) -> Detection:
    """Read a cloud, detect, and write the labeled result (when ``output_path`` is given)."""
    from mslcore import io

    if mesh_sampling == "vertices":  # a sampled surface is 100,000 points at most
        info = io.inspect_cloud(input_path)
        check_memory_for(info.n_points, config or DetectConfig(), float64=info.float64)
    start = time.perf_counter()
    cloud = io.read_cloud(input_path, mesh_sampling=mesh_sampling)
    read_s = time.perf_counter() - start
    result = detect(
        cloud.points, cloud.normals, config=config, progress=progress, model=model, in_place=True
    )
    result.timings = {"read": read_s, **result.timings}
    result.origin = cloud.origin
    if output_path is not None:
        start = time.perf_counter()
        io.write_detection(
            output_path, cloud, result, format=output_format, ascii=ascii, viewer=viewer
        )
        result.timings["write"] = time.perf_counter() - start
    return result
