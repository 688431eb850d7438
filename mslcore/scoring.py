"""Describe and classify a cloud, whole or in k-d tiles with checked halos (the core of
``mslcore.pipeline.detect``).

A cloud of at most ``DetectConfig.tile_points`` points is described whole. A larger one is cut
into k-d tiles (``mslcore.tiles``); its spacing unit, roughness and the outlier test's levels
are measured once (``survey_scale``) and frozen; each tile tests its own points for outliers
from the k-NN its features read anyway, and is described, less its outliers, with a halo wide
enough that every core point sees what it would see in the whole cloud, the outlier flags
included (checked on every tile from the neighbourhoods actually found and the flags'
dependence, and the halo grown where a point needs more, up to a limit past which a point is
taken to lie far from everything); probabilities and normals are scattered into input order,
with the graph edges that leave sharp points, so that the speck filter can run over the whole
cloud and count groups that cross tile borders whole.

The plan (``plan_cloud``) and the work of one tile (``score_tile``) are pure functions of
(cloud, config, tile), so a worker can run one tile alone (``worker.tiled``).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from mslcore.config import DetectConfig
from mslcore.features import (
    SURVEY_WINDOW,
    CloudScale,
    Features,
    Frame,
    _Stages,
    cloud_frame,
    compute_features,
    core_reach,
    rough_spacing,
    subset_frame,
    survey_scale,
)
from mslcore.flatness import flat_rows
from mslcore.memory import check_memory
from mslcore.noise import check_noise
from mslcore.outliers import OUTLIER_CONTEXT, flag_reach, outliers_from_knn
from mslcore.tiles import (
    HALO_GROWTH,
    TileCells,
    TilePlan,
    halo_needed,
    index_type,
    plan_tiles,
    refine_tiles,
    tile_region,
)

__all__ = [
    "CHUNK_ROWS",
    "CloudPlan",
    "CloudScores",
    "ScoreAssembly",
    "Scoring",
    "TileScores",
    "halo_needed",
    "plan_cloud",
    "score_cloud",
    "scored_rows",
    "score_tile",
    "sharp_edges",
]

CHUNK_ROWS = 16_384  # descriptor rows per inference batch (~65 MB at the default width)
# A tile's first halo, in spacings: core_reach tops out near 20 h on uniform clouds, the outlier
# flags within it read up to FLAG_REACH_LIMIT of the halo further, and the spacing that sizes
# it is a quick estimate (rough_spacing); with 24 h every tile of a 10M-point part had to be
# described twice.
HALO_SPACINGS = 28.0
HALO_TRIES = 3  # descriptions of one tile at most (the last is kept whatever its reach)
#: a halo never grows past this times the first. A core point whose dependence reaches further
#: lies far from everything (a stray the outlier test keeps, one of a fog of them: clean parts
#: reach at most 0.9 times the first halo) and is described with the halo the others need, so
#: that one such point cannot pull most of a cloud into a tile (memory stays set by tile size).
HALO_LIMIT = 4.0
#: an outlier candidate whose first test reads further than this times the first halo (6
#: spacings; a surface point's reads about 5) lies off the surface, and its flag is taken as
#: the tile finds it: a check that held every stray's reach would grow most tiles' halos by
#: half (BENCHMARKS.md, "Each tile tests its own outliers").
FLAG_REACH_LIMIT = 0.25


def sharp_edges(adjacency, rows: np.ndarray, names: np.ndarray | None = None) -> np.ndarray:
    """(2, e) the graph edges from ``rows`` to all their neighbours in ``adjacency`` (CSR),
    each end given as ``names[row]`` (a tile's rows as indices of the whole cloud), or as the
    row itself."""
    sub = adjacency[rows]
    start = np.repeat(rows, np.diff(sub.indptr))
    if names is None:
        return np.stack([start, sub.indices])
    return np.stack([names[start], names[sub.indices]])


class CloudScores(NamedTuple):
    """Per point of the cloud the network saw, in its order: each band's probability, the
    normals, the graph edges (2, e) from each point sharp at the detection's threshold to its
    graph neighbours (for the speck filter), the number of tiles, the spacing unit h, and the
    outlier flags the tiles found (probability and normals 0 there; None when the cloud was
    not tested tile by tile)."""

    probability: dict[str, np.ndarray]
    normals: np.ndarray
    edges: np.ndarray
    n_tiles: int
    unit: float = 0.0
    outliers: np.ndarray | None = None


class Scoring(NamedTuple):
    """How a cloud is scored, as one value a worker can rebuild for any tile: the runtime
    ``config``, the loaded ``model``, the network heads whose probabilities are kept
    (``bands``), and the ``threshold`` of ``config.band``, at which the sharp points' graph
    edges are kept for the speck filter."""

    config: DetectConfig
    model: object
    bands: tuple[str, ...]
    threshold: float


class CloudPlan(NamedTuple):
    """What every tile of a cloud shares, fixed before any tile is described: the tiles, the
    cloud's frozen scale (spacing unit, roughness) and the first halo width."""

    tiles: TilePlan
    scale: CloudScale
    halo: float
    # the tiles' k-d cells of SURVEY_WINDOW points, where the survey drew its windows and halos
    # are sought (None, as a worker reads a plan back: halos among whole tiles' points)
    cells: TileCells | None = None


class TileScores(NamedTuple):
    """One tile's answers, for its core points only (``point``: their input indices, in the
    tile's row order): each band's probability, the normals, the graph edges leaving its points
    sharp at the threshold (input indices), the seconds per stage, the halo the answers were
    described with (0 for a cloud described whole), and the input indices of its core points
    flagged as outliers (in none of the others)."""

    point: np.ndarray
    probability: dict[str, np.ndarray]
    normals: np.ndarray
    edges: np.ndarray
    timings: dict[str, float]
    halo: float
    outliers: np.ndarray


def scored_rows(features: Features) -> np.ndarray:
    """The core rows the network scores: all, or with ``config.skip_flat`` those that are not
    flat (``mslcore.flatness``; a point whose graph component is smaller than the largest
    scale is never taken for flat)."""
    if not features.config.skip_flat or features.smooth_normals is None:
        return np.arange(features.n_core)
    hood = features.largest
    flat = flat_rows(features.neighbour_data, hood, unit=features.unit, n_rows=features.n_core)
    return np.flatnonzero(~flat | hood.padded[: features.n_core])


def _score_rows(features: Features, model, bands, report):
    """Describe and classify the core rows the network scores (``scored_rows``; the others
    read 0) chunk by chunk (rows stay in cache, memory flat); ``report(fraction)`` after each
    chunk. Returns (band -> (n_core,) float32 in row order, the seconds spent describing, with
    the flatness test, and classifying)."""
    tick = time.perf_counter()
    scored = scored_rows(features)
    n = len(scored)
    predicted = {band: np.zeros(features.n_core, dtype=np.float32) for band in bands}
    spent = {"descriptors": time.perf_counter() - tick, "inference": 0.0}
    buffer = np.empty((min(n, CHUNK_ROWS), features.width), dtype=np.float32)  # one for all
    for start in range(0, n, CHUNK_ROWS):
        rows = scored[start : start + CHUNK_ROWS]
        tick = time.perf_counter()
        block = features.describe(rows, out=buffer[: len(rows)])
        tock = time.perf_counter()
        for band, p in model.predict_bands(block, bands).items():
            predicted[band][rows] = p
        spent["descriptors"] += tock - tick
        spent["inference"] += time.perf_counter() - tock
        report((start + len(rows)) / n)
    if n == 0:
        report(1.0)
    return predicted, spent


def plan_cloud(points: np.ndarray, *, config: DetectConfig, stages=None) -> CloudPlan:
    """Cut ``points`` into tiles of at most ``config.tile_points`` and freeze the cloud-level
    quantities every tile needs (``survey_scale``). Deterministic: any process that plans the
    same cloud with the same config gets the same plan. Raises ``noise.TooNoisy`` for a cloud
    to be seen coarser (``noise.check_noise``), before any tile is described."""
    stages = stages or _Stages(None)
    stages.begin("plan")
    tiles = plan_tiles(points, tile_points=config.tile_points)
    cells = refine_tiles(points, tiles, cell_points=SURVEY_WINDOW)
    spacing = rough_spacing(points, seed=config.seed)
    stages.begin("survey")
    scale = survey_scale(points, tiles, config=config, spacing=spacing, cells=cells.cells)
    stages.end()
    plan = CloudPlan(tiles, scale, HALO_SPACINGS * spacing, cells)
    check_noise(scale.roughness, len(points), config, plan)
    return plan


def score_tile(
    points,
    normals,
    plan: CloudPlan,
    t: int,
    scoring: Scoring,
    *,
    keys=None,
    report=None,
) -> TileScores:
    """Describe and classify tile ``t`` of ``plan`` with a halo that holds what its core
    depends on: ``plan.halo`` first, then, while some core point's dependence reaches past it
    (``halo_needed``), a wider one (at most HALO_TRIES descriptions, the last kept; never wider
    than HALO_LIMIT times the first, and core points reaching further do not widen it). The
    region's outliers are flagged from its own k-NN and left out; the halo must also hold
    what the flags of the points within the core's reach depend on (``outliers.flag_reach``).

    ``points`` may be the cloud in another row order (e.g. tile by tile, so that a tile reads a
    contiguous part of a file): then ``keys`` (n,) gives each row's input index and ``plan`` is
    in that row order. The answers are the same either way: a region holds the same points in
    the same order (core, then halo by input index). ``report(fraction)`` at each stage of
    each description (fractions up to 0.3, a try's share each) and as the tile's rows are
    classified: so a caller's cancel check raising from it stops the tile within a stage, not
    only once its descriptions (most of its time on a dense scan, whose halo grows) are done.
    """
    config = scoring.config
    halo, m = plan.halo, len(plan.tiles.core(t))
    limit = HALO_LIMIT * plan.halo
    tries = 1

    def described(_stage: str, _fraction: float) -> None:
        report(0.3 * (tries - 1) / HALO_TRIES)

    # a stage begun again adds to its time: every try counts
    stages = _Stages(None if report is None else described)
    for tries in range(1, HALO_TRIES + 1):
        ids = tile_region(points, plan.tiles, t, halo, cells=plan.cells)
        # a halo grown wide (a noisy dense scan: up to HALO_LIMIT times the first) can need
        # several times a tile's memory: refused as too large, not met by the OOM killer
        n = len(ids)
        check_memory(n, n, what=f"tile {t}'s {n} points ({m} its own, {n - m} of its halo)")
        if keys is not None:  # the halo in input order, as in the cloud's own row order
            ids[m:] = ids[m:][np.argsort(keys[ids[m:]], kind="stable")]
        names = ids if keys is None else keys[ids]
        region = _TileRegion(points[ids], None if normals is None else normals[ids], names, m)
        features, checks = _describe_region(region, plan.scale, config, stages)
        if features is None:  # next to no inliers: nothing here for the network to read
            break
        reach = core_reach(features)
        reach[reach > limit] = 0.0  # far from everything: takes what the others need
        core = region.described_points[features.order[: features.n_core]]
        needed = halo_needed(core, reach, plan.tiles, t)
        if checks is not None:  # the flags within that reach must be the whole cloud's
            at, depends = checks
            depends[depends > FLAG_REACH_LIMIT * plan.halo] = 0.0
            inside = _within(at, plan.tiles, t, needed)
            needed = max(needed, halo_needed(at[inside], depends[inside], plan.tiles, t))
        if needed <= halo or tries == HALO_TRIES:
            break
        halo = min(needed * HALO_GROWTH, limit)
    if report is not None:
        report(0.3)
    ids_type = index_type(len(points))  # half the memory of int64 edges
    outliers = region.names[:m][region.flagged[:m]].astype(ids_type)
    if features is None:
        return _unscored_tile(region, scoring.bands, stages.timings, halo, outliers, ids_type)
    rows, spent = _score_rows(
        features, scoring.model, scoring.bands, lambda f: report(0.3 + 0.7 * f) if report else None
    )
    point_of_row = region.rows(region.names)[features.order].astype(ids_type)
    sharp_rows = np.flatnonzero(rows[config.band] >= scoring.threshold)
    return TileScores(
        point=point_of_row[: features.n_core],
        probability=rows,
        normals=features.normals[: features.n_core].astype(np.float32),
        edges=sharp_edges(features.adjacency, sharp_rows, point_of_row),
        timings={**stages.timings, **spent},
        halo=halo,
        outliers=outliers,
    )


def tile_outliers(points, plan: CloudPlan, t: int, config: DetectConfig) -> np.ndarray:
    """The input rows of tile ``t``'s core that the outlier test flags, from the k-NN of its
    region with ``plan.halo`` and the cloud's frozen ``plan.scale.outliers``: as ``score_tile``'s
    first description flags them, without describing the tile (a preview's outliers,
    ``pipeline``). Empty where ``config`` tests none."""
    ids = tile_region(points, plan.tiles, t, plan.halo, cells=plan.cells)
    ratio, levels, m = config.outlier_ratio, plan.scale.outliers, len(plan.tiles.core(t))
    if ratio is None or levels is None or len(ids) <= OUTLIER_CONTEXT:
        return ids[:0]
    check_memory(len(ids), len(ids), what=f"tile {t}'s {len(ids)} points ({m} its own)")
    frame = cloud_frame(
        points[ids], config=config, n_core=m, scale=plan.scale, k=OUTLIER_CONTEXT + 1
    )
    flags = np.zeros(len(ids), dtype=bool)
    flags[frame.order] = outliers_from_knn(frame.points, *frame.knn, ratio=ratio, levels=levels)
    return ids[:m][flags[:m]]


def _within(points: np.ndarray, tiles: TilePlan, t: int, margin: float) -> np.ndarray:
    """(m,) bool: which ``points`` lie within ``margin`` of tile ``t``'s box."""
    return ((points >= tiles.lower[t] - margin) & (points <= tiles.upper[t] + margin)).all(axis=1)


def _unscored_tile(region, bands, timings, halo, outliers, ids_type) -> TileScores:
    """The answers of a tile whose region has next to no inliers: its core inliers read 0."""
    point = region.names[: region.n_core][~region.flagged[: region.n_core]].astype(ids_type)
    return TileScores(
        point=point,
        probability={band: np.zeros(len(point), dtype=np.float32) for band in bands},
        normals=np.zeros((len(point), 3), dtype=np.float32),
        edges=np.zeros((2, 0), dtype=ids_type),
        timings=timings,
        halo=halo,
        outliers=outliers,
    )


class _TileRegion:
    """A tile's region: its core and halo rows (core first) with their input ``names``, which
    of them the outlier test flagged, and the rows described (``described``: the others; their
    points ``described_points``)."""

    def __init__(self, points, normals, names, n_core: int) -> None:
        self.points, self.normals, self.names, self.n_core = points, normals, names, n_core
        self.flagged = np.zeros(len(points), dtype=bool)
        self.described: np.ndarray | slice = slice(None)
        self.described_points = points

    def describe_only(self, kept: np.ndarray) -> None:
        """Describe the rows ``kept`` (increasing) alone."""
        self.described, self.described_points = kept, self.points[kept]

    def rows(self, values: np.ndarray | None) -> np.ndarray | None:
        """``values`` (one per region row) of the rows described."""
        return None if values is None else values[self.described]


def _describe_region(region: _TileRegion, scale: CloudScale, config: DetectConfig, stages):
    """The features of a tile region's points other than its outliers (tested here, from the
    region's own k-NN, with the cloud's frozen ``scale.outliers``), and the outlier test's
    candidates (their input coordinates, and how far each one's flag depends:
    ``outliers.flag_reach``), None when not tested. The features are None when too few
    inliers are left to describe."""
    m, testing = region.n_core, config.outlier_ratio is not None and scale.outliers is not None
    stages.begin("graph")
    wide = OUTLIER_CONTEXT + 1 if testing else 0
    frame = cloud_frame(region.points, config=config, n_core=m, scale=scale, k=wide)
    checks = None
    if testing and len(region.points) > OUTLIER_CONTEXT:
        stages.begin("outliers")
        ratio, levels = config.outlier_ratio, scale.outliers
        flags = outliers_from_knn(frame.points, *frame.knn, ratio=ratio, levels=levels)
        rows, reach = flag_reach(*frame.knn, ratio=ratio, levels=levels)
        checks = (region.points[frame.order[rows]], reach)
        region.flagged[frame.order] = flags
        if flags.any():
            kept = np.flatnonzero(~region.flagged)
            m = int((kept < region.n_core).sum())
            if m == 0 or len(kept) <= max(config.scales):
                stages.end()
                return None, checks
            region.describe_only(kept)
            points = region.described_points
            frame = subset_frame(frame, kept, points, config=config, origin=scale.origin)
    features = compute_features(
        region.described_points,
        region.rows(region.normals),
        config=config,
        stages=stages,
        n_core=m,
        scale=scale,
        frame=frame,
    )
    return features, checks


class ScoreAssembly:
    """Scatters tiles' answers into input order; ``result()`` checks that every point was
    answered exactly once, scored or flagged as an outlier (the tiling's invariant), and
    returns the ``CloudScores`` (with the outlier flags when ``tested``: the tiles tested
    their own points)."""

    def __init__(self, n: int, bands, *, tested: bool = False) -> None:
        self.scores = CloudScores(
            {band: np.empty(n, dtype=np.float32) for band in bands},
            np.empty((n, 3), dtype=np.float32),
            [],
            0,
            outliers=np.zeros(n, dtype=bool) if tested else None,
        )
        self.done = np.zeros(n, dtype=bool)
        self.timings: dict[str, float] = {}

    def add(self, tile: TileScores) -> None:
        if len(tile.outliers) and self.scores.outliers is None:
            raise RuntimeError("a tile flagged outliers in a cloud not tested tile by tile")
        for answered in (tile.point, tile.outliers):
            if self.done[answered].any():
                raise RuntimeError("a tile answers points another tile did (a tiling bug)")
            self.done[answered] = True
        for band, values in tile.probability.items():
            self.scores.probability[band][tile.point] = values
            self.scores.probability[band][tile.outliers] = 0.0
        self.scores.normals[tile.point] = tile.normals
        self.scores.normals[tile.outliers] = 0.0
        if self.scores.outliers is not None:
            self.scores.outliers[tile.outliers] = True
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
    points,
    normals,
    scoring: Scoring,
    *,
    stages: _Stages | None = None,
    frame: Frame | None = None,
) -> CloudScores:
    """Each of ``scoring.bands``' probability, the normals and the sharp points' graph edges for
    every point of ``points`` (whole or in tiles, see the module docstring); ``frame``: the
    whole cloud's ``features.cloud_frame``, when at hand. Invariant checked: every point is
    described exactly once."""
    stages = stages or _Stages(None)
    config = scoring.config
    assembly = ScoreAssembly(len(points), scoring.bands)
    if len(points) <= config.tile_points:
        features = compute_features(points, normals, config=config, stages=stages, frame=frame)
        check_noise(features.roughness, len(points), config)  # before the network's time
        stages.begin("descriptors")
        rows, spent = _score_rows(features, scoring.model, scoring.bands, stages.report)
        stages.end()
        for stage, seconds in spent.items():
            stages.record(stage, seconds)
        sharp_rows = np.flatnonzero(rows[config.band] >= scoring.threshold)
        assembly.add(
            TileScores(
                features.order,
                rows,
                features.normals,
                sharp_edges(features.adjacency, sharp_rows, features.order),
                {},
                0.0,
                np.zeros(0, dtype=np.int64),
            )
        )
        return assembly.result(unit=features.unit)
    plan = plan_cloud(points, config=config, stages=stages)
    n_tiles = plan.tiles.n_tiles
    assembly = ScoreAssembly(len(points), scoring.bands, tested=plan.scale.outliers is not None)

    def report(t, inner):
        if stages.progress is not None:
            stages.progress("tiles", (t + inner) / n_tiles)

    for t in range(n_tiles):
        tile = score_tile(points, normals, plan, t, scoring, report=lambda f, t=t: report(t, f))
        report(t + 1, 0.0)
        assembly.add(tile)
        del tile
    stages.timings.update({k: stages.timings.get(k, 0.0) + v for k, v in assembly.timings.items()})
    return assembly.result(unit=plan.scale.unit)
