"""Network inputs of a cloud, or of one tile of it: graph, normals, neighbourhoods, descriptors.

``compute_features`` is shared by ``detect`` and training, so the two cannot drift apart. It
works on a spatially sorted copy of the points (cache-friendly graph walks). Its points are named
by their coordinates (``duplicates.point_keys``), so given the cloud's spacing unit and
roughness (``CloudScale``) and which of its points are the ones to describe (the first
``n_core``; the rest are a halo), it computes for a tile exactly what the whole cloud would give
its core points, whatever their rows.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import cached_property
from typing import NamedTuple

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from mslcore.bounds import bounds
from mslcore.config import ROUGHNESS_MIN_POINTS, SMOOTH_NORMAL_K, SPACING_K, DetectConfig
from mslcore.descriptors import (
    Layout,
    describe_neighbourhoods,
    neighbour_data,
    neighbourhood_eigenvalues,
)
from mslcore.din import din_neighbourhoods, knn_neighbourhoods
from mslcore.duplicates import point_keys
from mslcore.graph import knn_query, knn_subset, laplace_graph
from mslcore.morton import spatial_order
from mslcore.normals import estimate_normals, pca_normals, robust_and_pca_normals
from mslcore.outliers import (
    FAR_SPACINGS,
    OUTLIER_CONTEXT,
    OUTLIER_K,
    OutlierLevels,
    outlier_levels,
    outliers_from_knn,
)
from mslcore.tiles import HALO_GROWTH, TilePlan, halo_needed, plan_tiles, tile_region

Progress = Callable[[str, float], None]
NORMAL_NEIGHBOURS = 24  # the largest patch of the robust normals (normals.robust_normals scales)
SURVEY_POINTS = 100_000  # points a tiled cloud's unit and roughness are measured on, at most
SURVEY_HALO = 8.0  # survey windows' first halo, in spacings: the smallest scale's rings and k-NN
#: a survey window's halo never grows past this times the first (112 spacings: as wide as a
#: tile's halo may grow, ``scoring.HALO_LIMIT`` times ``HALO_SPACINGS``); a core point reaching
#: further lies far from everything and is measured with what the others need
SURVEY_GROWTH_LIMIT = 14.0
SURVEY_WINDOW = 4_096  # points per survey window of a cloud above SURVEY_POINTS
SPACING_CAP_PERCENTILE = 99.9  # the spacing unit's areas are capped here (``spacing_unit``)
_ROUGH_SAMPLE = 50_000  # points of the quick spacing estimate that sizes halos


class Features:
    """Network inputs of a cloud, in a spatial (cache-friendly) order of its points.

    Row i belongs to ``points[order[i]]``: reordering the small outputs back is far cheaper than
    reordering the descriptors. ``describe(rows)`` computes the descriptor rows of a slice, so
    inference can go chunk by chunk and never hold the whole (n, width) matrix;
    ``descriptors`` is every row at once (training).

    Per scale, a row holds its s x len(features) neighbour values, then (with ``eigenvalues``)
    the neighbourhood's two eigenvalue ratios, then (with ``edge_fit``) its two-plane fits on
    the chosen and on the smooth normals, then (with ``roughness``) the cloud's roughness;
    scales concatenated.

    For a tile, rows ``0 .. n_core - 1`` are its core (the points to describe) and the rest its
    halo; ``reach`` (n,) is how far each row's normals and k-NN rows depend on (``core_reach``).
    """

    def __init__(
        self,
        points,
        normals,
        smooth_normals,
        neighbourhoods,
        unit,
        order,
        config,
        adjacency=None,
        roughness=None,
        n_core=None,
        reach=None,
    ):
        self.points, self.normals, self.smooth_normals = points, normals, smooth_normals
        self.neighbourhoods, self.unit = neighbourhoods, unit
        self._frozen_roughness = roughness  # the whole cloud's, when this is one tile of it
        self.adjacency = adjacency  # the Laplace graph over the rows (for the speck filter)
        self.order, self.config = order, config
        self.n_core = len(order) if n_core is None else n_core
        self.reach = reach
        self.n_extra = config.extra_width
        self.width = sum(s * len(config.features) + self.n_extra for s in config.scales)

    @cached_property
    def neighbour_data(self) -> np.ndarray:
        """(n, 9) float64 rows of position, normal and smooth normal: every kernel's gather
        reads one row per neighbour (``descriptors.neighbour_data``)."""
        smooth = self.normals if self.smooth_normals is None else self.smooth_normals
        return neighbour_data(self.points, self.normals, smooth)

    @cached_property
    def roughness(self) -> float | None:
        """The cloud's roughness input (None without ``config.roughness``); clouds under
        ROUGHNESS_MIN_POINTS read 0: on so few points curvature reads as noise."""
        if not self.config.roughness:
            return None
        if self._frozen_roughness is not None:
            return self._frozen_roughness
        if len(self.points) < ROUGHNESS_MIN_POINTS:
            return 0.0
        ratios = neighbourhood_eigenvalues(self.points, self.neighbourhoods[0])
        return cloud_roughness(ratios[:, 0])

    @property
    def largest(self):
        """The largest scale's neighbourhoods (what a row's descriptors reach furthest by)."""
        return max(self.neighbourhoods, key=lambda h: h.indices.shape[1])

    @property
    def padded(self) -> np.ndarray:
        """(n_core,) bool (DIN; (n,) for k-NN neighbourhoods), points whose graph component
        was smaller than the largest scale."""
        return self.neighbourhoods[0].padded

    @property
    def descriptors(self) -> np.ndarray:
        """(n_core, width) float32, every core row's descriptors at once."""
        return self.describe(slice(0, self.n_core))

    def describe(self, rows: slice | np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
        """(rows, width) float32 descriptors of some core rows (a slice, or an index array),
        written into ``out`` when given (a C-contiguous (rows, width) float32 buffer reused
        chunk after chunk: a fresh block of this size is a fresh mapping, zero-filled page by
        page)."""
        if isinstance(rows, slice):
            rows = slice(*rows.indices(self.n_core)[:2])
            n = rows.stop - rows.start
        else:
            rows = np.asarray(rows, dtype=np.int64)
            if len(rows) and (rows.min() < 0 or rows.max() >= self.n_core):
                raise ValueError(f"rows must be core rows, 0 .. {self.n_core - 1}")
            n = len(rows)
        if out is None:
            out = np.empty((n, self.width), dtype=np.float32)
        elif out.shape != (n, self.width) or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out must be C-contiguous ({n}, {self.width}) float32")
        return describe_neighbourhoods(
            self.neighbour_data,
            self.neighbourhoods,
            self.layouts,
            out,
            unit=self.unit,
            rows=rows,
            serialization=self.config.serialization,
            features=self.config.features,
            fit_columns=(3, 6),  # on the normals, then on the smooth normals
            roughness=self.roughness or 0.0,  # None without config.roughness: then unused
        )

    @property
    def layouts(self) -> list[Layout]:
        """Where each scale's quantities go in a descriptor row: its serialised channels, then
        (as the config asks) its eigenvalue ratios, two-plane fits and the cloud's roughness."""
        config, layouts, column = self.config, [], 0
        for s in config.scales:
            cnc = column
            column += s * len(config.features)
            extra = {}
            for name, size, wanted in (
                ("eigenvalues", 2, config.eigenvalues),
                ("fit", 6, config.edge_fit),
                ("roughness", 1, config.roughness),
            ):
                if wanted:
                    extra[name] = column
                    column += size
            layouts.append(Layout(cnc, **extra))
        return layouts


def cloud_roughness(smallest_ratios: np.ndarray) -> float:
    """10th percentile of sqrt(lambda_0 / sum lambda) over the neighbourhoods: the flattest
    tenth of the surface, where only noise lifts lambda_0 (curvature lifts the median): about 0
    for a clean sampling, 0.05 at 0.12 % noise, 0.12 at 0.3 % (20k-point CAD parts)."""
    return float(np.sqrt(np.percentile(smallest_ratios, 10)))


class _Stages:
    """Times stages and reports progress as (stage, fraction of that stage)."""

    def __init__(self, progress: Progress | None) -> None:
        self.progress = progress
        self.timings: dict[str, float] = {}
        self._stage, self._start = None, 0.0

    def begin(self, stage: str) -> None:
        self.end()
        self._stage, self._start = stage, time.perf_counter()
        self.report(0.0)

    def report(self, fraction: float) -> None:
        if self.progress is not None and self._stage is not None:
            self.progress(self._stage, float(fraction))

    def record(self, stage: str, seconds: float) -> None:
        """A stage timed by the caller (stages that run interleaved, chunk by chunk)."""
        self.timings[stage] = seconds
        if self.progress is not None:
            self.progress(stage, 1.0)

    def end(self) -> None:
        """Close the current stage; a stage begun again adds to its time."""
        if self._stage is not None:
            seconds = time.perf_counter() - self._start
            self.timings[self._stage] = self.timings.get(self._stage, 0.0) + seconds
            self.report(1.0)
            self._stage = None


def spacing_areas(distances: np.ndarray) -> np.ndarray:
    """(n,) float64 surface area each point owns, pi r^2 / SPACING_K with r its SPACING_K-th
    neighbour's distance (k-NN distances, self first): the disc of radius r holds SPACING_K
    points."""
    k = min(SPACING_K, distances.shape[1] - 1)
    return np.pi * distances[:, k].astype(np.float64) ** 2 / k


def estimated_spacing(distances: np.ndarray) -> float:
    """The nominal spacing h = sqrt(area / n) of BENCHMARKS.md, estimated from k-NN distances
    (self first) as ``spacing_unit`` of their ``spacing_areas``. Independent of the sampling
    pattern (the mean neighbour distance is ~0.5 h for random, ~0.9 h for blue noise)."""
    return spacing_unit(spacing_areas(distances))


def spacing_unit(areas: np.ndarray) -> float:
    """h = the root of the mean of ``areas`` (n,), each capped at their SPACING_CAP_PERCENTILE
    and at the area of a point FAR_SPACINGS times the median spacing from its neighbours: far,
    sparse points that the outlier test keeps would otherwise own much of the cloud's area.
    60 points spread over 0.5 units, 1,000 units off a 100k-point part (a group too large for
    strays): h +37 % and 3,075 labels of the part changed with the plain mean, 0.03 % and 5
    with the cap. A fog of strays, 0.23 % of a 1M-point cloud, each nearer other strays than
    the part: h +68 % at the percentile, +4 % with both caps. A cloud's sparsest 0.1 % are
    capped (the scan set's far faces are sparse: capping 0.5 % cost it 0.002 F1), and only a
    cloud with more far points than that meets the second cap."""
    far = FAR_SPACINGS**2 * np.median(areas)
    cap = min(np.percentile(areas, SPACING_CAP_PERCENTILE), far)
    return float(max(np.sqrt(np.minimum(areas, cap).mean()), 1e-12))


class CloudScale(NamedTuple):
    """The cloud-level inputs every tile of a cloud shares, frozen before tiling.

    unit : the spacing unit h (``estimated_spacing``) that distances are divided by.
    roughness : the cloud's roughness input (``cloud_roughness``), or None without it.
    origin : (3,) float64, the centre of the cloud's bounding box, subtracted from every
        coordinate: the features are translation invariant, float rounding is not, so every
        tile computes on the very numbers the whole cloud would (and on georeferenced scans,
        far from their origin, the small numbers keep their precision).
    outliers : the outlier test's ``OutlierLevels``, with which every tile tests its own
        points; None when outliers are not looked for.
    """

    unit: float
    roughness: float | None
    origin: np.ndarray
    outliers: OutlierLevels | None = None


class Frame(NamedTuple):
    """A cloud's rows as ``compute_features`` lays them out, with their k-NN.

    order : (n,) row -> index of the point (spatial order, core rows first).
    points : (n, 3) float64 rows, relative to the frame's origin.
    knn : [distances, indices], (n, >= knn_width) each, of the rows (``graph.knn_query``,
        cells sized for ``knn_width``): a wider query is still the features' query in its
        first ``knn_width`` columns. ``compute_features`` empties the list once it has read
        it, so the k-NN (most of a frame's memory) is freed before the neighbourhoods are
        made, whoever still holds the frame.
    """

    order: np.ndarray
    points: np.ndarray
    knn: list[np.ndarray]


def _needs_smooth_normals(config: DetectConfig) -> bool:
    """Whether the descriptors read the PCA normals over SMOOTH_NORMAL_K neighbours."""
    return "cnc_smooth" in config.features or config.edge_fit


def knn_width(config: DetectConfig) -> int:
    """Neighbours per point (self included) that the graph and the normals read: one k-NN
    query serves them all."""
    smooth_k = SMOOTH_NORMAL_K if _needs_smooth_normals(config) else 0
    return max(NORMAL_NEIGHBOURS, config.normal_k, config.graph_k + 1, smooth_k)


def cloud_frame(
    points: np.ndarray,
    *,
    config: DetectConfig,
    n_core: int | None = None,
    scale: CloudScale | None = None,
    k: int = 0,
) -> Frame:
    """The rows and k-NN ``compute_features`` works on (arguments as there), the query
    widened to ``k`` neighbours when that is more than ``knn_width(config)``."""
    n = len(points)
    n_core = n if n_core is None else int(n_core)
    order = spatial_order(points[:n_core])
    if n_core < n:
        order = np.concatenate([order, n_core + spatial_order(points[n_core:])])
    origin = bounding_centre(points) if scale is None else scale.origin
    rows = np.take(np.asarray(points, dtype=np.float64), order, axis=0)  # faster than [order]
    rows -= origin
    width = min(n, knn_width(config))
    return Frame(order, rows, list(knn_query(rows, min(n, max(width, k)), cell_k=width)))


def subset_frame(
    frame: Frame,
    kept: np.ndarray,
    points: np.ndarray,
    *,
    config: DetectConfig,
    origin: np.ndarray | None = None,
) -> Frame:
    """The frame of a cloud's points ``kept`` ((m,) increasing indices into the frame's cloud,
    m >= 1; ``points`` (m, 3) those points), made from the whole cloud's frame (``n_core`` all
    of it, as ``cloud_frame`` makes it): their rows in the same order, relative to the centre of
    their own bounding box (or to ``origin``: a tile's, ``CloudScale.origin``) as
    ``cloud_frame`` would lay them out, each row's k-NN the cloud's less the points left out
    (``graph.knn_subset``): a point flagged after the query costs no second query. Empties
    ``frame.knn``."""
    position = np.full(len(frame.order), -1, dtype=np.int64)
    position[kept] = np.arange(len(kept))
    at = position[frame.order]  # each row's point in the subset, -1 where left out
    order = at[at >= 0]
    rows = np.take(np.asarray(points, dtype=np.float64), order, axis=0)
    rows -= bounding_centre(points) if origin is None else origin
    width = min(len(order), knn_width(config))
    knn = knn_subset(rows, tuple(frame.knn), np.flatnonzero(at >= 0), width)
    frame.knn.clear()
    return Frame(order, rows, list(knn))


def compute_features(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    *,
    config: DetectConfig = DetectConfig(),
    stages: _Stages | None = None,
    n_core: int | None = None,
    scale: CloudScale | None = None,
    frame: Frame | None = None,
) -> Features:
    """Graph, normals and neighbourhoods of a cloud (or of one tile of one), ready to describe.

    Parameters
    ----------
    points : (n, 3) float
    normals : (n, 3) float, optional
        The input's normals (used by ``config.normals`` "input" and "auto").
    config : DetectConfig
    stages : times the stages and reports progress.
    n_core : int, optional
        Only the first ``n_core`` points are to be described (a tile's core; the rest is its
        halo): they take rows ``0 .. n_core - 1``. Default: every point.
    scale : CloudScale, optional
        The whole cloud's unit and roughness when ``points`` is one tile of it; measured on
        ``points`` when None.
    frame : Frame, optional
        ``cloud_frame(points, ...)`` with the same config, n_core and scale, when the caller
        already made it (to share its k-NN, e.g. with the outlier test); made here when None.

    Returns
    -------
    Features
        Rows in a spatial order (core rows first); ``order[r]`` is the point of row r; the
        coordinates relative to ``scale.origin`` (or to the centre of ``points``' bounding box).
    """
    stages = stages or _Stages(None)
    n_core = len(points) if n_core is None else int(n_core)
    stages.begin("graph")
    if frame is None:
        frame = cloud_frame(points, config=config, n_core=n_core, scale=scale)
    elif len(frame.order) != len(points):
        raise ValueError(f"the frame is of {len(frame.order)} points, not {len(points)}")
    elif len(frame.knn) != 2:
        raise ValueError("the frame's k-NN was read already: a frame serves one compute_features")
    order = frame.order
    keys = point_keys(points)[order]  # DIN draws by these: the same in any tile, any order
    points = frame.points
    normals = None if normals is None else normals[order]
    smooth = _needs_smooth_normals(config)
    width = min(len(points), knn_width(config))
    knn = (frame.knn[0][:, :width], frame.knn[1][:, :width])  # a wider query's first columns
    frame.knn.clear()  # the k-NN is the frame's bulk (16 bytes a neighbour): ours from here
    graph = laplace_graph(points, k=config.graph_k, knn=knn)
    stages.begin("normals")
    method = config.normals
    if method == "auto":
        method = "robust" if normals is None else "input"
    if method == "robust" and smooth:  # both from one pass over the patches
        unit_normals, smooth_normals = robust_and_pca_normals(
            points, k=config.normal_k, pca_k=SMOOTH_NORMAL_K, neighbours=knn[1]
        )
    else:
        unit_normals = estimate_normals(
            points, method=method, k=config.normal_k, normals=normals, neighbours=knn[1]
        )
        smooth_normals = (
            pca_normals(points, k=SMOOTH_NORMAL_K, neighbours=knn[1]) if smooth else None
        )
    reach = _dependency_radius(knn[0], config.normal_k)
    unit = estimated_spacing(knn[0]) if scale is None else scale.unit
    del knn  # the last hold on the k-NN: freed before the neighbourhoods, the largest arrays
    stages.begin("neighbourhoods")
    if config.neighbourhood == "din":
        neighbourhoods = din_neighbourhoods(
            graph.adjacency, config.scales, seed=config.seed, keys=keys, centres=n_core
        )
    else:
        neighbourhoods = knn_neighbourhoods(points, config.scales, tree=cKDTree(points))
    stages.end()
    return Features(
        points,
        unit_normals.astype(np.float64),
        smooth_normals,
        neighbourhoods,
        unit,
        order,
        config,
        graph.adjacency,
        None if scale is None else scale.roughness,
        n_core,
        reach,
    )


def _dependency_radius(distances: np.ndarray, normal_k: int) -> np.ndarray:
    """(n,) float32: how far from each point the points lie that its own normals and k-NN rows
    depend on: the robust normals weigh patches of up to NORMAL_NEIGHBOURS points centred at the
    point's ``normal_k`` nearest neighbours and, in their second round, at those neighbours'
    choices (two hops); the smooth normals its SMOOTH_NORMAL_K nearest. From the k-NN
    distances, which in a tile are at least the whole cloud's, so the bound stays safe."""
    last = distances.shape[1] - 1
    hop = distances[:, min(normal_k, last + 1) - 1]
    patch = distances[:, min(NORMAL_NEIGHBOURS, last + 1) - 1]
    return np.maximum(2 * hop + patch, distances[:, last]).astype(np.float32)


def core_reach(features: Features) -> np.ndarray:
    """(n_core,) float32 per core row: the radius around it that its descriptors depend on
    (its largest neighbourhood's members, each with its ``reach``). A tile whose halo is at
    least the largest of these describes its core exactly as the whole cloud would."""
    return _reach_kernel(features.points, features.largest.indices, features.reach, features.n_core)


@nb.njit(cache=True, parallel=True)
def _reach_kernel(points, indices, reach, n_core):
    out = np.empty(n_core, dtype=np.float32)
    for i in nb.prange(n_core):
        best = reach[i]
        for t in range(indices.shape[1]):
            j = indices[i, t]
            dx = points[j, 0] - points[i, 0]
            dy = points[j, 1] - points[i, 1]
            dz = points[j, 2] - points[i, 2]
            best = max(best, np.sqrt(dx * dx + dy * dy + dz * dz) + reach[j])
        out[i] = best
    return out


def bounding_centre(points: np.ndarray) -> np.ndarray:
    """(3,) float64 centre of the points' bounding box."""
    lower, upper = bounds(points)
    return (lower + upper) / 2.0


def rough_spacing(points: np.ndarray, seed: int = 0) -> float:
    """A quick estimate of the spacing h from a random sample (sizes halos; never a network
    input): the sample's points own its whole surface, so h^2 ~ sample mean area x m / n."""
    n = len(points)
    sample = points[np.random.default_rng(seed).choice(n, min(n, _ROUGH_SAMPLE), replace=False)]
    distances, _ = cKDTree(sample).query(sample, k=min(len(sample), SPACING_K + 1), workers=-1)
    return float(max(spacing_unit(spacing_areas(distances)) * np.sqrt(len(sample) / n), 1e-12))


def _survey_window(points, plan: TilePlan, t: int, spacing, origin, testing, config):
    """Window ``t``'s (core size, names, points, its k-NN's width, k-NN), the k-NN widened to
    the outlier test's context when ``testing``. The halo starts at SURVEY_HALO spacings and is
    regrown, once, while a core point's reads reach past it: twice its widest neighbour's
    distance, for the test's context and their own neighbours, and the smallest scale's rings
    (a sparse part of a cloud of mixed density reaches many spacings)."""
    halo = SURVEY_HALO * spacing
    limit = SURVEY_GROWTH_LIMIT * halo
    core = plan.core(t)
    for tries in (1, 2):
        ids = tile_region(points, plan, t, halo)
        local = points[ids] - origin
        k = min(len(local), max(SPACING_K, config.graph_k) + 1)
        wide = OUTLIER_CONTEXT + 1 if testing and len(local) > OUTLIER_CONTEXT else k
        knn = knn_query(local, wide, cell_k=k)
        reach = 2.0 * knn[0][: len(core), -1]
        reach[reach > limit] = 0.0  # far from everything: measured with what the others need
        needed = halo_needed(points[core], reach, plan, t)
        if needed <= halo or tries == 2:
            return len(core), ids, local, k, knn
        halo = min(needed * HALO_GROWTH, limit)


def survey_scale(
    points: np.ndarray,
    plan: TilePlan,
    *,
    config: DetectConfig,
    spacing: float,
    cells: TilePlan | None = None,
) -> CloudScale:
    """The unit and roughness of a cloud cut into tiles, measured as ``compute_features``
    measures them on a whole cloud (same k-NN, graph and smallest-scale neighbourhoods), on
    windows of the cloud with a halo of SURVEY_HALO ``spacing``: every tile whole when the
    cloud has at most SURVEY_POINTS points (then the figures are the whole cloud's), else a
    stratified sample of the cloud's k-d cells of SURVEY_WINDOW points (one drawn from each run
    of k cells in k-d order, k such that about SURVEY_POINTS points are measured): cells of
    equal counts, evenly spread, so the sample weighs every part of the cloud as the whole
    cloud's mean and percentile do. ``cells``: those cells when at hand (``refine_tiles`` of
    ``plan`` at SURVEY_WINDOW points: the cells of a fine plan of the whole cloud, found tile
    by tile in a fraction of its time). With ``config.outlier_ratio``, each window's own
    outliers are left out first (``outliers.outliers_from_knn`` on the window), and the
    windows' k-th neighbour distances give the ``OutlierLevels`` every tile tests with."""
    n = len(points)
    stride = max(1, int(round(n / SURVEY_POINTS)))
    origin = bounding_centre(points)
    windows = range(plan.n_tiles)
    if stride > 1:  # windows from a fine k-d plan of the whole cloud, so lookups stay local
        plan = plan_tiles(points, tile_points=SURVEY_WINDOW) if cells is None else cells
        # one cell drawn from each run of `stride` cells: a fixed pick (every k-th) would take
        # the same corner of every k-d split, which a density gradient turns into a bias
        starts = np.arange(0, plan.n_tiles, stride)
        sizes = np.minimum(stride, plan.n_tiles - starts)
        windows = starts + np.random.default_rng(config.seed).integers(0, sizes)
    testing = config.outlier_ratio is not None
    queried = [
        _survey_window(points, plan, int(t), spacing, origin, testing, config) for t in windows
    ]
    levels = None
    if testing:  # the test's levels from every window's core, then each window's own strays
        distance = [
            knn[0][:window, OUTLIER_K]
            for window, _, _, _, knn in queried
            if knn[0].shape[1] > OUTLIER_CONTEXT
        ]
        levels = outlier_levels(np.concatenate(distance)) if distance else None
    areas, ratios = [], []
    for window, ids, local, k, knn in queried:
        if levels is not None and knn[0].shape[1] > OUTLIER_CONTEXT:
            flagged = outliers_from_knn(local, *knn, ratio=config.outlier_ratio, levels=levels)
            if flagged.any():  # left out, as the tiles leave theirs out
                kept = np.flatnonzero(~flagged)
                window, ids, local = int((kept < window).sum()), ids[kept], local[kept]
                knn = knn_subset(local, knn, kept, min(k, len(kept)))
        knn = (knn[0][:, :k], knn[1][:, :k])
        if not window:
            continue
        areas.append(spacing_areas(knn[0][:window]))
        if config.roughness and len(local) > config.scales[0]:
            smallest = (config.scales[0],)
            if config.neighbourhood == "din":
                graph = laplace_graph(local, k=config.graph_k, knn=knn)
                hood = din_neighbourhoods(
                    graph.adjacency,
                    smallest,
                    seed=config.seed,
                    keys=point_keys(points[ids]),
                    centres=window,
                )
            else:
                hood = knn_neighbourhoods(local, smallest)
            ratios.append(neighbourhood_eigenvalues(local, hood[0], slice(0, window))[:, 0])
    # no window kept a core point (a cloud of strays): the quick estimate stands in
    unit = spacing_unit(np.concatenate(areas)) if areas else spacing
    if not config.roughness:
        return CloudScale(unit, None, origin, levels)
    few = n < ROUGHNESS_MIN_POINTS or not ratios
    roughness = 0.0 if few else cloud_roughness(np.concatenate(ratios))
    return CloudScale(unit, roughness, origin, levels)
