"""The one pipeline: simplify -> graph -> neighbourhoods -> normals -> descriptors -> network.

``detect`` is shared by the CLI, the worker, training (through ``compute_features``) and tests,
so training and inference cannot drift apart.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from mslcore.config import (
    FEATURE_FIELDS,
    ROUGHNESS_MIN_POINTS,
    SMOOTH_NORMAL_K,
    SPACING_K,
    DetectConfig,
)
from mslcore.descriptors import (
    describe_neighbourhoods,
    neighbour_data,
    neighbourhood_eigenvalues,
)
from mslcore.din import din_neighbourhoods, knn_neighbourhoods
from mslcore.errors import InputError
from mslcore.graph import knn_query, laplace_graph
from mslcore.io import validate_points
from mslcore.normals import estimate_normals, pca_normals, robust_and_pca_normals
from mslcore.result import Detection
from mslcore.simplify import simplify

Progress = Callable[[str, float], None]
CHUNK_ROWS = 16_384  # descriptor rows per inference batch (~65 MB at the default width)
NORMAL_NEIGHBOURS = 24  # the largest patch of the robust normals (normals.robust_normals scales)
STAGES = ("simplify", "graph", "neighbourhoods", "normals", "descriptors", "inference", "map_back")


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
    """

    def __init__(
        self, points, normals, smooth_normals, neighbourhoods, unit, order, config, adjacency=None
    ):
        self.points, self.normals, self.smooth_normals = points, normals, smooth_normals
        self.neighbourhoods, self.unit = neighbourhoods, unit
        self.adjacency = adjacency  # the Laplace graph over the rows (for drop_specks)
        self.order, self.config = order, config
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
        if len(self.points) < ROUGHNESS_MIN_POINTS:
            return 0.0
        ratios = neighbourhood_eigenvalues(self.points, self.neighbourhoods[0])
        return cloud_roughness(ratios[:, 0])

    @property
    def padded(self) -> np.ndarray:
        """(n,) bool, points whose graph component was smaller than the largest scale."""
        return self.neighbourhoods[0].padded

    @property
    def descriptors(self) -> np.ndarray:
        return self.describe(slice(0, len(self.order)))

    def describe(self, rows: slice) -> np.ndarray:
        """(rows, width) float32 descriptors of a contiguous slice of rows."""
        start, stop, _ = rows.indices(len(self.order))
        n, n_channels = stop - start, len(self.config.features)
        out = np.empty((n, self.width), dtype=np.float32)
        roughness = self.roughness
        column = 0
        for s, hood in zip(self.config.scales, self.neighbourhoods):
            cnc = out[:, column : column + s * n_channels].reshape(n, s, n_channels)
            column += s * n_channels
            eigenvalues = fit = None
            if self.config.eigenvalues:
                eigenvalues = out[:, column : column + 2]
                column += 2
            if self.config.edge_fit:
                fit = out[:, column : column + 6]  # on the normals, then on the smooth normals
                column += 6
            describe_neighbourhoods(
                self.neighbour_data,
                hood,
                unit=self.unit,
                rows=slice(start, stop),
                serialization=self.config.serialization,
                features=self.config.features,
                cnc_out=cnc,
                eigenvalues_out=eigenvalues,
                fit_columns=(3, 6),
                fit_out=fit,
            )
            if self.config.roughness:
                out[:, column] = roughness
                column += 1
        return out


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
        if self._stage is not None:
            self.timings[self._stage] = time.perf_counter() - self._start
            self.report(1.0)
            self._stage = None


def estimated_spacing(distances: np.ndarray) -> float:
    """The nominal spacing h = sqrt(area / n) of BENCHMARK.md, estimated from k-NN distances
    (self first): the disc of the SPACING_K-th neighbour holds SPACING_K points, so each point
    owns pi r^2 / SPACING_K of the surface; h is the root of their mean. Independent of the
    sampling pattern (the mean neighbour distance is ~0.5 h for random, ~0.9 h for blue noise)."""
    k = min(SPACING_K, distances.shape[1] - 1)
    area = np.pi * distances[:, k].astype(np.float64) ** 2 / k
    return float(max(np.sqrt(area.mean()), 1e-12))


def spatial_order(points: np.ndarray) -> np.ndarray:
    """A Morton (Z-order) permutation: nearby points get nearby indices, so graph walks stay in cache."""
    span = np.ptp(points, axis=0).max()
    cells = ((points - points.min(axis=0)) / (span if span > 0 else 1.0) * 1023).astype(np.uint64)
    code = np.zeros(len(points), dtype=np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((cells[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


def compute_features(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    *,
    config: DetectConfig = DetectConfig(),
    stages: _Stages | None = None,
) -> Features:
    """Graph, neighbourhoods and normals of an (already simplified) cloud, ready to describe.

    The work runs on a spatially sorted copy (cache-friendly graph walks); ``Features.order``
    says which point each row belongs to.
    """
    stages = stages or _Stages(None)
    order = spatial_order(points)
    points = points[order]
    normals = None if normals is None else normals[order]
    stages.begin("graph")
    # one k-NN query serves the graph and the normals
    smooth = "cnc_smooth" in config.features or config.edge_fit
    width = max(
        NORMAL_NEIGHBOURS, config.normal_k, config.graph_k + 1, SMOOTH_NORMAL_K if smooth else 0
    )
    knn = knn_query(points, min(len(points), width))
    graph = laplace_graph(points, k=config.graph_k, knn=knn)
    stages.begin("neighbourhoods")
    if config.neighbourhood == "din":
        neighbourhoods = din_neighbourhoods(graph.adjacency, config.scales, seed=config.seed)
    else:
        neighbourhoods = knn_neighbourhoods(points, config.scales, tree=cKDTree(points))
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
    stages.end()
    return Features(
        points,
        unit_normals.astype(np.float64),
        smooth_normals,
        neighbourhoods,
        estimated_spacing(knn[0]),
        order,
        config,
        graph.adjacency,
    )


def group_sizes(adjacency, sharp: np.ndarray) -> np.ndarray:
    """Per point, the size of its connected group of detections over the graph ``adjacency``
    (0 where ``sharp`` is False)."""
    sharp = np.asarray(sharp, dtype=bool)
    sizes = np.zeros(len(sharp), dtype=np.int64)
    if sharp.any():
        index = np.flatnonzero(sharp)
        _, component = connected_components(adjacency[index][:, index], directed=False)
        sizes[index] = np.bincount(component)[component]
    return sizes


def drop_specks(adjacency, sharp: np.ndarray, min_points: int) -> np.ndarray:
    """``sharp`` without its connected groups (over the graph ``adjacency``) of fewer than
    ``min_points`` points: a sharp edge is a curve, and a lone detection or two on a smooth
    surface is noise, not a feature (it would make an edge-free part read as having one)."""
    if min_points <= 1:
        return np.asarray(sharp, dtype=bool)
    return group_sizes(adjacency, sharp) >= min_points


class BandScores:
    """Each band's probability per input point from one pass (``detect_bands``), and the labels
    ``detect`` would give at any threshold and speck size."""

    def __init__(self, rows: dict[str, np.ndarray], row: np.ndarray, adjacency, min_points: dict):
        self._rows, self._row, self._adjacency = rows, row, adjacency
        self.min_points = min_points  # band -> the model's (or the config's) speck size
        self.probability = {band: p[row] for band, p in rows.items()}

    def labels(self, band: str, threshold: float, min_points: int | None = None) -> np.ndarray:
        size = self.min_points[band] if min_points is None else min_points
        return drop_specks(self._adjacency, self._rows[band] >= threshold, size)[self._row]

    def group_sizes(self, band: str, threshold: float) -> np.ndarray:
        """Per input point, the size of its group of detections at ``threshold`` (0: none):
        the labels at any speck size m are ``sizes >= max(m, 1)``, from one pass."""
        return group_sizes(self._adjacency, self._rows[band] >= threshold)[self._row]


def _prepare(points, normals, config, model):
    """Validated inputs, the model, and the runtime config with the model's feature fields."""
    from mslcore.model import load_model  # torch loads here, not at import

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
    model = model or load_model(config.model_path, config.device)
    config = config.with_(**{f: getattr(model.config, f) for f in FEATURE_FIELDS})
    try:
        model.require(config.band)
    except ValueError as exc:
        raise InputError(str(exc), "no_thin_band") from None
    return points, normals, config, model


def _classify(points, normals, config, model, stages, bands):
    """Simplify, describe and classify chunk by chunk (rows stay in cache, memory stays flat).

    Returns the kept points, the features, each input point's feature row, and each band's
    probability per feature row.
    """
    stages.begin("simplify")
    kept = simplify(points, target_points=config.target_points, seed=config.seed)
    sub_points = points[kept.indices]
    if len(sub_points) <= max(config.scales):
        raise InputError(
            f"need more than {max(config.scales)} points after simplification, got {len(sub_points)}",
            "too_few_points",
        )
    features = compute_features(
        sub_points, None if normals is None else normals[kept.indices], config=config, stages=stages
    )
    stages.begin("descriptors")
    n, spent = len(features.order), {"descriptors": 0.0, "inference": 0.0}
    predicted = {band: np.empty(n, dtype=np.float32) for band in bands}
    for start in range(0, n, CHUNK_ROWS):
        rows = slice(start, min(n, start + CHUNK_ROWS))
        tick = time.perf_counter()
        block = features.describe(rows)
        tock = time.perf_counter()
        for band, p in model.predict_bands(block, bands).items():
            predicted[band][rows] = p
        spent["descriptors"] += tock - tick
        spent["inference"] += time.perf_counter() - tock
        stages.report(rows.stop / n)
    stages.end()
    for stage, seconds in spent.items():
        stages.record(stage, seconds)
    stages.begin("map_back")
    # kept point j -> its row in the features, then every input point -> its representative's row
    row = np.empty(n, dtype=np.int64)
    row[features.order] = np.arange(n)
    return kept, features, row[kept.representative], predicted


def detect(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    config: DetectConfig | None = None,
    progress: Progress | None = None,
    model=None,
) -> Detection:
    """Probability and label of lying on a sharp edge, for every input point in input order.

    points : (n, 3) float; normals : optional (n, 3), used when ``config.normals == "input"``.
    config : runtime settings (band, threshold, normals method, simplification target, device);
        the feature settings (scales, neighbourhood, serialization, features) come from the model.
    progress : called as progress(stage, fraction); an exception it raises aborts the run
        (the worker cancels jobs that way).
    model : a ``LoadedModel``; the shipped default (or ``config.model_path``) when None.
    """
    points, normals, config, model = _prepare(points, normals, config, model)
    threshold = model.threshold_for(config.band) if config.threshold is None else config.threshold
    stages = _Stages(progress)
    kept, features, row, predicted = _classify(
        points, normals, config, model, stages, (config.band,)
    )
    min_points = _min_points(config, model)
    sharp = drop_specks(features.adjacency, predicted[config.band] >= threshold, min_points)
    result = Detection(
        points=points,
        normals=features.normals[row].astype(np.float32),
        sharpness=predicted[config.band][row],
        labels=sharp[row],
        threshold=float(threshold),
        band=config.band,
        min_feature_points=min_points,
        model=model.info,
        kept_indices=kept.indices,
    )
    stages.end()
    result.timings = stages.timings
    return result


def detect_bands(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    config: DetectConfig | None = None,
    model=None,
) -> BandScores:
    """Every band's probability per input point ("standard", and "thin" when the model has
    it) from one pass, and their labels at any threshold: the heads share the descriptors and
    the network, so scoring both outputs (``mslnet eval``) costs one detection, not two."""
    points, normals, config, model = _prepare(points, normals, config, model)
    bands = ("standard", "thin") if model.has_thin else ("standard",)
    _, features, row, predicted = _classify(points, normals, config, model, _Stages(None), bands)
    sizes = {band: _min_points(config.with_(band=band), model) for band in bands}
    return BandScores(predicted, row, features.adjacency, sizes)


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
