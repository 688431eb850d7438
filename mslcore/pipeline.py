"""The one pipeline: outliers -> [simplify] -> tiles -> graph -> neighbourhoods -> normals
-> descriptors -> network -> specks, at the cloud's own resolution and in memory bounded by the
tile size.

``detect`` is shared by the CLI, the worker, evaluation and tests; training describes clouds
with the same ``compute_features``, so training and inference cannot drift apart.

Stray points (``mslcore.outliers``) are flagged on the whole cloud first and left out of
everything after: the network describes the other points, and the outliers are put back last,
never sharp.

A cloud of at most ``DetectConfig.tile_points`` points is described whole. A larger one is cut
into k-d tiles (``mslcore.tiles``); its spacing unit and roughness are measured once
(``survey_scale``) and frozen; each tile is described with a halo wide enough that every core
point sees what it would see in the whole cloud (checked on every tile from the neighbourhoods
actually found, and the halo grown where a point needs more); probabilities and normals are
scattered into input order, and the speck filter runs over the whole cloud's graph, so groups
that cross tile borders count whole.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from mslcore.config import FEATURE_FIELDS, DetectConfig
from mslcore.errors import InputError
from mslcore.features import (
    CloudScale,
    Features,
    Progress,
    _Stages,
    compute_features,
    core_reach,
    rough_spacing,
    survey_scale,
)
from mslcore.io import validate_points
from mslcore.outliers import find_outliers
from mslcore.result import Detection
from mslcore.simplify import simplify
from mslcore.tiles import TilePlan, plan_tiles, tile_region

__all__ = ["CloudScale", "Features", "compute_features", "detect", "detect_bands", "detect_file"]

CHUNK_ROWS = 16_384  # descriptor rows per inference batch (~65 MB at the default width)
# A tile's first halo, in spacings: core_reach tops out near 20 h on uniform clouds, and the
# spacing that sizes it is a quick estimate (rough_spacing); with 20 h one of the four tiles of a
# 1M-point part had to be described twice.
HALO_SPACINGS = 24.0
HALO_GROWTH = 1.15  # a halo found too narrow is regrown to this times the reach it lacked
HALO_TRIES = 3  # descriptions of one tile at most (the last is kept whatever its reach)
#: share of a detection's time per stage, for an overall progress fraction (measured at 100k
#: points whole and at 1M in tiles, BENCHMARKS.md); "tiles" reports tiles done / total.
STAGE_SHARES = {
    "read": 0.02,
    "outliers": 0.03,
    "simplify": 0.03,
    "plan": 0.01,
    "survey": 0.04,
    "graph": 0.14,
    "neighbourhoods": 0.10,
    "normals": 0.07,
    "descriptors": 0.58,
    "inference": 0.01,
    "tiles": 0.86,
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


def sharp_edges(adjacency, rows: np.ndarray, names: np.ndarray | None = None) -> np.ndarray:
    """(2, e) the graph edges from ``rows`` to all their neighbours in ``adjacency`` (CSR),
    each end given as ``names[row]`` (a tile's rows as indices of the whole cloud), or as the
    row itself."""
    sub = adjacency[rows]
    start = np.repeat(rows, np.diff(sub.indptr))
    if names is None:
        return np.stack([start, sub.indices])
    return np.stack([names[start], names[sub.indices]])


def edge_group_sizes(sharp: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Per point, the size of its connected group of detections over the graph edges ``edges``
    (2, e), which must hold every edge leaving a sharp point (``sharp_edges``); 0 where
    ``sharp`` is False. Tiles' edges are simply concatenated, so groups join across tiles."""
    sharp = np.asarray(sharp, dtype=bool)
    sizes = np.zeros(len(sharp), dtype=np.int64)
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

    def group_sizes(self, band: str, threshold: float) -> np.ndarray:
        """Per input point, the size of its group of detections at ``threshold`` (0: none):
        the labels at any speck size m are ``sizes >= max(m, 1)``, from one pass."""
        return self._per_point(group_sizes(self._adjacency, self._rows[band] >= threshold))


def prepare(points, normals, config, model):
    """Validated inputs, the model, and the runtime config with the model's feature fields
    (what ``detect`` starts with)."""
    config = config or DetectConfig()
    points = validate_points(points)
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != points.shape:
            raise InputError(
                f"normals must match points {points.shape}, got {normals.shape}", "bad_shape"
            )
    if config.normals == "input" and normals is None:
        raise InputError(
            "normals='input' needs normals in the input; use --normals robust or pca",
            "missing_normals",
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
        raise InputError(str(exc), "no_thin_band") from None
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


def inliers_of(outliers: np.ndarray | None) -> np.ndarray | None:
    """The indices of the points the network describes; None when that is every point."""
    if outliers is None or not outliers.any():
        return None
    return np.flatnonzero(~outliers)


class CloudScores(NamedTuple):
    """Per point of the cloud the network saw, in its order: each band's probability, the
    normals, the graph edges (2, e) from each point sharp at the detection's threshold to its
    graph neighbours (for the speck filter), the number of tiles and the spacing unit h."""

    probability: dict[str, np.ndarray]
    normals: np.ndarray
    edges: np.ndarray
    n_tiles: int
    unit: float = 0.0


class CloudPlan(NamedTuple):
    """What every tile of a cloud shares, fixed before any tile is described: the tiles, the
    cloud's frozen scale (spacing unit, roughness) and the first halo width."""

    tiles: TilePlan
    scale: CloudScale
    halo: float


class TileScores(NamedTuple):
    """One tile's answers, for its core points only (``point``: their input indices, in the
    tile's row order): each band's probability, the normals, the graph edges leaving its points
    sharp at the threshold (input indices), and the seconds per stage."""

    point: np.ndarray
    probability: dict[str, np.ndarray]
    normals: np.ndarray
    edges: np.ndarray
    timings: dict[str, float]


def _score_rows(features: Features, model, bands, report):
    """Describe and classify the core rows chunk by chunk (rows stay in cache, memory flat);
    ``report(fraction)`` after each chunk. Returns (band -> (n_core,) float32 in row order,
    the seconds spent describing and classifying)."""
    n = features.n_core
    predicted = {band: np.empty(n, dtype=np.float32) for band in bands}
    spent = {"descriptors": 0.0, "inference": 0.0}
    for start in range(0, n, CHUNK_ROWS):
        rows = slice(start, min(n, start + CHUNK_ROWS))
        tick = time.perf_counter()
        block = features.describe(rows)
        tock = time.perf_counter()
        for band, p in model.predict_bands(block, bands).items():
            predicted[band][rows] = p
        spent["descriptors"] += tock - tick
        spent["inference"] += time.perf_counter() - tock
        report(rows.stop / n)
    return predicted, spent


def plan_cloud(points: np.ndarray, *, config: DetectConfig, stages=None) -> CloudPlan:
    """Cut ``points`` into tiles of at most ``config.tile_points`` and freeze the cloud-level
    quantities every tile needs (``survey_scale``). Deterministic: any process that plans the
    same cloud with the same config gets the same plan."""
    stages = stages or _Stages(None)
    stages.begin("plan")
    tiles = plan_tiles(points, tile_points=config.tile_points)
    spacing = rough_spacing(points, seed=config.seed)
    stages.begin("survey")
    scale = survey_scale(points, tiles, config=config, spacing=spacing)
    stages.end()
    return CloudPlan(tiles, scale, HALO_SPACINGS * spacing)


def score_tile(
    points,
    normals,
    plan: CloudPlan,
    t: int,
    *,
    config,
    model,
    bands,
    threshold,
    keys=None,
    report=None,
) -> TileScores:
    """Describe and classify tile ``t`` of ``plan`` with a halo that holds what its core
    depends on: ``plan.halo`` first, then, while some core point reaches further, a wider one
    (at most HALO_TRIES descriptions; the last is kept).

    ``points`` may be the cloud in another row order (e.g. tile by tile, so that a tile reads a
    contiguous part of a file): then ``keys`` (n,) gives each row's input index and ``plan`` is
    in that row order. The answers are the same either way: a region holds the same points in
    the same order (core, then halo by input index), and the features depend on input indices
    only through ``keys``. ``report(fraction)`` as the tile's rows are classified.
    """
    halo, m = plan.halo, len(plan.tiles.core(t))
    for _ in range(HALO_TRIES):
        ids = tile_region(points, plan.tiles, t, halo)
        if keys is not None:  # the halo in input order, as in the cloud's own row order
            ids[m:] = ids[m:][np.argsort(keys[ids[m:]], kind="stable")]
        names = ids if keys is None else keys[ids]
        stages = _Stages(None)
        features = compute_features(
            points[ids],
            None if normals is None else normals[ids],
            config=config,
            stages=stages,
            keys=names,
            n_core=m,
            scale=plan.scale,
        )
        reach = float(core_reach(features).max())
        if reach <= halo:
            break
        halo = reach * HALO_GROWTH
    if report is not None:
        report(0.3)
    rows, spent = _score_rows(
        features, model, bands, lambda f: report(0.3 + 0.7 * f) if report else None
    )
    index_type = np.int32 if len(points) < 2**31 else np.int64  # half the memory of edges
    point_of_row = names[features.order].astype(index_type)
    sharp_rows = np.flatnonzero(rows[config.band] >= threshold)
    return TileScores(
        point=point_of_row[:m],
        probability=rows,
        normals=features.normals[:m].astype(np.float32),
        edges=sharp_edges(features.adjacency, sharp_rows, point_of_row),
        timings={**stages.timings, **spent},
    )


class ScoreAssembly:
    """Scatters tiles' answers into input order; ``result()`` checks that every point was
    answered exactly once (the tiling's invariant) and returns the ``CloudScores``."""

    def __init__(self, n: int, bands) -> None:
        self.scores = CloudScores(
            {band: np.empty(n, dtype=np.float32) for band in bands},
            np.empty((n, 3), dtype=np.float32),
            [],
            0,
        )
        self.done = np.zeros(n, dtype=bool)
        self.timings: dict[str, float] = {}

    def add(self, tile: TileScores) -> None:
        if self.done[tile.point].any():
            raise RuntimeError("a tile answers points another tile did (a tiling bug)")
        self.done[tile.point] = True
        for band, values in tile.probability.items():
            self.scores.probability[band][tile.point] = values
        self.scores.normals[tile.point] = tile.normals
        self.scores.edges.append(tile.edges)
        for stage, seconds in tile.timings.items():
            self.timings[stage] = self.timings.get(stage, 0.0) + seconds

    def result(self, *, unit: float) -> CloudScores:
        """The cloud's scores; ``unit`` is its spacing unit h (the plan's, or the whole
        cloud's features')."""
        if not self.done.all():
            raise RuntimeError(f"{int((~self.done).sum())} points were in no tile (a tiling bug)")
        edges = np.concatenate(self.scores.edges, axis=1)
        return self.scores._replace(edges=edges, n_tiles=len(self.scores.edges), unit=unit)


def score_cloud(
    points, normals, *, config, model, bands, threshold, stages: _Stages | None = None
) -> CloudScores:
    """Each band's probability, the normals and the sharp points' graph edges for every point
    of ``points`` (whole or in tiles, see the module docstring); ``threshold`` applies to
    ``config.band``. Invariant checked: every point is described exactly once."""
    stages = stages or _Stages(None)
    assembly = ScoreAssembly(len(points), bands)
    if len(points) <= config.tile_points:
        features = compute_features(points, normals, config=config, stages=stages)
        stages.begin("descriptors")
        rows, spent = _score_rows(features, model, bands, stages.report)
        stages.end()
        for stage, seconds in spent.items():
            stages.record(stage, seconds)
        sharp_rows = np.flatnonzero(rows[config.band] >= threshold)
        assembly.add(
            TileScores(
                features.order,
                rows,
                features.normals,
                sharp_edges(features.adjacency, sharp_rows, features.order),
                {},
            )
        )
        return assembly.result(unit=features.unit)
    plan = plan_cloud(points, config=config, stages=stages)
    n_tiles = plan.tiles.n_tiles

    def report(t, inner):
        if stages.progress is not None:
            stages.progress("tiles", (t + inner) / n_tiles)

    for t in range(n_tiles):
        tile = score_tile(
            points,
            normals,
            plan,
            t,
            config=config,
            model=model,
            bands=bands,
            threshold=threshold,
            report=lambda f, t=t: report(t, f),
        )
        report(t + 1, 0.0)
        assembly.add(tile)
        del tile
    stages.timings.update({k: stages.timings.get(k, 0.0) + v for k, v in assembly.timings.items()})
    return assembly.result(unit=plan.scale.unit)


def detect(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    config: DetectConfig | None = None,
    progress: Progress | None = None,
    model=None,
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

    At full resolution (``config.target_points`` None, the default) the network sees every
    point; with ``target_points`` the cloud is first simplified to about that many points
    (a quick preview) and each point takes its nearest kept point's answer.
    """
    points, normals, config, model = prepare(points, normals, config, model)
    threshold = threshold_of(config, model)
    stages = _Stages(progress)
    outliers = screen_outliers(points, config, stages)
    cloud, cloud_normals = _subset(points, normals, inliers_of(outliers))
    seen, seen_normals, kept = _preview(cloud, cloud_normals, config, stages)
    if len(seen) <= max(config.scales):
        why = " after the preview's simplification" if kept is not None else ""
        if len(cloud) < len(points):
            why += f" and {len(points) - len(cloud)} outliers (see outlier_ratio)"
        raise InputError(
            f"need more than {max(config.scales)} points (the largest neighbourhood), got "
            f"{len(seen)}{why}",
            "too_few_points",
        )
    scores = score_cloud(
        seen,
        seen_normals,
        config=config,
        model=model,
        bands=(config.band,),
        threshold=threshold,
        stages=stages,
    )
    return finish_detection(
        points,
        scores,
        config=config,
        model=model,
        threshold=threshold,
        kept=kept,
        outliers=outliers,
        stages=stages,
    )


def finish_detection(
    points, scores: CloudScores, *, config, model, threshold, kept=None, outliers=None, stages=None
) -> Detection:
    """The ``Detection`` of ``points`` from their ``scores`` (of the points other than
    ``outliers``): labels at ``threshold`` less specks (groups joined across tiles), mapped
    back to every input point after a preview, outliers put back never sharp."""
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
    whole graph) at full resolution unless ``config.target_points`` asks for a preview."""
    points, normals, config, model = prepare(points, normals, config, model)
    bands = ("standard", "thin") if model.has_thin else ("standard",)
    inliers = inliers_of(screen_outliers(points, config))
    cloud, cloud_normals = _subset(points, normals, inliers)
    cloud, cloud_normals, kept = _preview(cloud, cloud_normals, config, _Stages(None))
    representative = np.arange(len(cloud)) if kept is None else kept.representative
    features = compute_features(cloud, cloud_normals, config=config)
    rows, _ = _score_rows(features, model, bands, lambda fraction: None)
    row = np.empty(len(cloud), dtype=np.int64)
    row[features.order] = np.arange(len(cloud))
    row = row[representative]
    if inliers is not None:
        row = _scatter(row + 1, inliers, len(points)) - 1  # -1: an outlier
    sizes = {band: _min_points(config.with_(band=band), model) for band in bands}
    return BandScores(rows, row, features.adjacency, sizes)


def _preview(points, normals, config: DetectConfig, stages: _Stages):
    """The points (and normals) the network sees, and the ``Simplification`` behind them: the
    cloud itself and None at full resolution, else its preview's kept points."""
    if config.target_points is None or len(points) <= config.target_points:
        return points, normals, None
    stages.begin("simplify")
    kept = simplify(points, target_points=config.target_points, seed=config.seed)
    return points[kept.indices], None if normals is None else normals[kept.indices], kept


def threshold_of(config: DetectConfig, model) -> float:
    """The threshold of the config's band: its own, else the model card's."""
    return model.threshold_for(config.band) if config.threshold is None else config.threshold


def _min_points(config: DetectConfig, model) -> int:
    """The speck size of the config's band: its own, else the model card's."""
    if config.min_feature_points is not None:
        return config.min_feature_points
    return model.min_points_for(config.band)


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

    start = time.perf_counter()
    cloud = io.read_cloud(input_path, mesh_sampling=mesh_sampling)
    read_s = time.perf_counter() - start
    result = detect(cloud.points, cloud.normals, config=config, progress=progress, model=model)
    result.timings = {"read": read_s, **result.timings}
    if output_path is not None:
        start = time.perf_counter()
        io.write_detection(
            output_path, cloud, result, format=output_format, ascii=ascii, viewer=viewer
        )
        result.timings["write"] = time.perf_counter() - start
    return result
