"""Stray points: points far from any surface, flagged before anything is described.

A scanner leaves stray returns around a part: isolated points in the air, and small groups
floating off the surface (dust, a mixed pixel at a silhouette, a reflection). They are not on
any edge, and kept in the cloud they would pull their neighbours' normals and descriptors.
``find_outliers`` flags them with the standard statistical test on k-NN distances, made
local so that a cloud whose density varies (a scan: dense near the sensor, sparse far away)
is judged against its own spacing everywhere:

    point i is an outlier  <=>  d_k(i) > ratio * q75{ d_k(j) : j among i's C nearest }
                            or  d_k(i) > ratio * q50{ ... }  and  d_k(i) > 8 * q50{ d_k }
                            or  d_k(i) > 8 * q50{ d_k }  and  i's C nearest fill space

where d_k is the distance to the k-th nearest other point, q75 the upper quartile and q50
the median (of the context, and last of the whole cloud). A lone
stray point, or a group of up to k points, reaches its k-th neighbour only across the gap to
the surface, while its C nearest points are mostly surface points at the local spacing; a
surface point reads a ratio near 1 (about 1.4 at the rim of an open sheet). The upper
quartile keeps a point beside a denser region judged by its own side; far out in the air,
where a stray's nearest points are partly other strays, the median is used. The test is
repeated (at most three times) with the points already flagged left out of every context. A
group of more than about C / 4 points near the surface, or C / 2 far from it, reads as
surface: it is one, as far as a point cloud can tell. A fog of strays (spread through the air,
each nearer other strays than the surface) would read as a sparse surface too: far out, a point
whose C + 1 points' covariance has its smallest eigenvalue above FOG_SPREAD of their sum is
taken for one, for they fill space where a surface, even at a corner of three faces, lies
near a plane. Density may vary as it likes, smoothly or in steps of up to about 4
times the points per area (overlapping scans: about one point in 10,000 flagged); at steps of 6-10 times (a face seen head-on
beside one seen at a grazing angle), 0.01-0.1 % of the points, on the sparse side along the
step, read as outliers (BENCHMARKS.md, "Stray points").

The test is deterministic (exact k-NN distances, whatever the thread count). It needs two
cloud-wide distances (``OutlierLevels``) and otherwise only each point's surroundings, so a
tiled cloud freezes the levels before tiling and each tile tests its own points from the k-NN
its features read anyway (``scoring.score_tile``; ``flag_reach`` says how far a flag reads).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from mslcore.morton import spatial_order

__all__ = [
    "OUTLIER_CONTEXT",
    "OUTLIER_K",
    "OutlierLevels",
    "find_outliers",
    "flag_reach",
    "outlier_levels",
    "outliers_from_knn",
]

#: the k of the k-th neighbour distance: groups of up to this many stray points are caught.
OUTLIER_K = 10
#: the nearest points whose distances set a point's local spacing.
OUTLIER_CONTEXT = 32
_PREFILTER_PERCENTILE = 1.0  # candidates: d_k above ratio times this percentile of d_k
#: the percentile of the context's distances taken as the local spacing: above the median,
#: so that a point beside a denser region (a step in density) is judged by its own side.
LOCAL_PERCENTILE = 75.0
#: beyond this many times the cloud's median k-th neighbour distance a point is far from any
#: surface, and judged by the median of its context instead: strays out in the air, whose
#: nearest points are partly other strays, would skew the upper quartile.
FAR_SPACINGS = 8.0
#: the smallest share of its context's covariance (smallest eigenvalue over their sum) that
#: makes a far point one of a fog: a fog of strays reads 0.13-0.25 (10th-90th percentile), a
#: surface 0-0.1 and a corner of three faces up to about 0.15 (BENCHMARKS.md, "Strays at 1M
#: points"); only points FAR_SPACINGS out are judged by it, and no surface point of the
#: validation scans was that far from its neighbours (1 of 320,000).
FOG_SPREAD = 0.1
_PASSES = 3  # tests; each after the first judges the rest by the points not yet flagged
_CHUNK = 1 << 18  # candidate rows queried at a time (bounded memory)


class OutlierLevels(NamedTuple):
    """The two cloud-level distances of the test, from every point's k-th neighbour distance:
    ``floor``, its _PREFILTER_PERCENTILE (only points beyond ``ratio`` times it are tested),
    and ``far``, FAR_SPACINGS times its median (beyond it a point is judged as one far out).
    A tiled cloud freezes them before tiling (``features.survey_scale``)."""

    floor: float
    far: float


def outlier_levels(distance: np.ndarray) -> OutlierLevels:
    """The ``OutlierLevels`` of a cloud (or a fair sample of it) from its points' k-th
    neighbour distances (n,)."""
    return OutlierLevels(
        float(np.percentile(distance, _PREFILTER_PERCENTILE)),
        float(FAR_SPACINGS * np.median(distance)),
    )


def _check_options(ratio: float, k: int, context: int) -> None:
    if not ratio > 1.0:
        raise ValueError(f"ratio must be > 1, got {ratio}")
    if not 1 <= k < context:
        raise ValueError(f"need 1 <= k < context, got k={k}, context={context}")


def find_outliers(
    points: np.ndarray,
    *,
    ratio: float,
    k: int = OUTLIER_K,
    context: int = OUTLIER_CONTEXT,
    workers: int = -1,
) -> np.ndarray:
    """Flag the points far from any surface (see the module docstring).

    Parameters
    ----------
    points : (n, 3) float
        The cloud, finite.
    ratio : float
        How many times its local spacing a point's k-th neighbour distance may be; > 1
        (``DetectConfig.outlier_ratio`` holds the default).
    k : int
        The neighbour whose distance is tested (groups of up to ``k`` stray points are found).
    context : int
        The nearest points whose k-th neighbour distances give the local spacing; > k.
    workers : int
        Threads of the k-NN queries (-1: all); the answer does not depend on it.

    Returns
    -------
    (n,) bool
        True for an outlier. A cloud of at most ``context`` points has none.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    _check_options(ratio, k, context)
    n = len(points)
    if n <= context:
        return np.zeros(n, dtype=bool)
    # The tree is built on the points in Morton order, and queried in its leaf order, where
    # consecutive points share their tree walk and its cache lines: on a large cloud in input
    # (scan or random) order each lookup would miss them. Each answer is the same in any order.
    order = spatial_order(points)
    flagged = np.empty(n, dtype=bool)
    flagged[order] = _find(points[order], ratio=ratio, k=k, context=context, workers=workers)
    return flagged


def _find(points, *, ratio, k, context, workers) -> np.ndarray:
    """``find_outliers`` of ``points`` as they are laid out (in chunks: no further copy)."""
    n = len(points)
    tree = cKDTree(points, balanced_tree=False)  # sliding midpoints: built in half the time
    leaf = tree.indices
    rank = np.empty(n, dtype=np.intp)
    rank[leaf] = np.arange(n)
    distance = np.empty(n)
    for start in range(0, n, _CHUNK):
        rows = leaf[start : start + _CHUNK]
        distance[rows] = tree.query(points[rows], k=[k + 1], workers=workers)[0][:, 0]

    def near(rows):
        by_leaf = np.argsort(rank[rows], kind="stable")
        out = np.empty((len(rows), context + 1), dtype=np.intp)
        out[by_leaf] = tree.query(points[rows[by_leaf]], k=context + 1, workers=workers)[1]
        return out

    return _flag(points, distance, near, ratio=ratio, context=context)


def outliers_from_knn(
    points: np.ndarray,
    distances: np.ndarray,
    indices: np.ndarray,
    *,
    ratio: float,
    k: int = OUTLIER_K,
    context: int = OUTLIER_CONTEXT,
    levels: OutlierLevels | None = None,
) -> np.ndarray:
    """``find_outliers`` from a k-NN of the cloud already at hand (the k-NN that
    ``compute_features`` queries anyway), so the test costs no query of its own.

    Parameters
    ----------
    points : (n, 3) float
        The points the k-NN is of.
    distances, indices : (n, >= context + 1) float, int
        Every point's nearest points, itself first, ascending (``graph.knn_query``); with
        fewer than ``context + 1`` columns only when n <= ``context``.
    ratio, k, context
        As in ``find_outliers``.
    levels : OutlierLevels, optional
        The whole cloud's, when the k-NN is of one tile of it; else the points' own.

    Returns
    -------
    (n,) bool
        ``find_outliers``' answer: the same distances and contexts, except where points tie
        at a context's last rank (then either k-NN's choice is a nearest set). In a tile, the
        answer of a point is the whole cloud's where ``flag_reach`` says it can be.
    """
    _check_options(ratio, k, context)
    n = len(distances)
    if n <= context:
        return np.zeros(n, dtype=bool)
    if distances.shape[1] <= context or indices.shape != distances.shape:
        raise ValueError(f"need (n, >{context}) distances and indices, got {distances.shape}")
    points = np.asarray(points, dtype=np.float64)
    if points.shape != (n, 3):
        raise ValueError(f"need ({n}, 3) points, got {points.shape}")
    return _flag(
        points,
        distances[:, k],
        lambda rows: indices[rows, : context + 1],
        ratio=ratio,
        context=context,
        levels=levels,
    )


def flag_reach(
    distances: np.ndarray,
    indices: np.ndarray,
    *,
    ratio: float,
    levels: OutlierLevels,
    k: int = OUTLIER_K,
    context: int = OUTLIER_CONTEXT,
) -> tuple[np.ndarray, np.ndarray]:
    """Which points' flags ``outliers_from_knn`` could set, and how far from each the points
    lie that its first test reads, so that a tile can check that its halo held them.

    Only a candidate (k-th neighbour distance above ``ratio * levels.floor``) can be flagged;
    a tile's k-NN distances are at least the whole cloud's, so a point no candidate there is
    none in the whole cloud, and its flag (False) is exact. A candidate's first test reads its
    context and their k-th neighbours: the radius is the largest context distance plus that
    neighbour's own k-th distance. The later passes re-test only candidates beside points just
    flagged (a group of strays), and what they read is not bounded here.

    distances, indices : (n, >= context + 1), as ``outliers_from_knn`` takes them.
    Returns (rows (c,) int, the candidates; reach (c,) float64).
    """
    distance = distances[:, k]
    rows = np.flatnonzero(distance > ratio * levels.floor)
    reach = np.empty(len(rows))
    for start in range(0, len(rows), _CHUNK):  # bounded memory
        part = rows[start : start + _CHUNK]
        gap, near = distances[part, : context + 1], indices[part, : context + 1]
        reach[start : start + len(part)] = (gap + distance[near]).max(axis=1)
    return rows, reach


def _flag(points, distance, near, *, ratio, context, levels=None) -> np.ndarray:
    """The passes of the test: ``distance`` (n,) each point's k-th neighbour distance,
    ``near(rows)`` (len(rows), context + 1) the indices of those points' nearest, self first;
    ``levels`` the cloud's (None: from ``distance``)."""
    n = len(distance)
    flagged = np.zeros(n, dtype=bool)
    levels = outlier_levels(distance) if levels is None else levels
    # Only points far above the cloud's smallest spacings can fail the local test.
    candidates = np.flatnonzero(distance > ratio * levels.floor)
    far = levels.far
    rows = candidates
    for _ in range(_PASSES):
        found = np.zeros(len(rows), dtype=bool)
        for start in range(0, len(rows), _CHUNK):
            part = rows[start : start + _CHUNK]
            nearest = near(part)
            upper, middle = _local_spacing(nearest[:, 1:], distance, flagged)
            tested = distance[part]
            out = tested > far
            fog = np.zeros(len(part), dtype=bool)
            fog[out] = _spread(points, nearest[out]) > FOG_SPREAD
            found[start : start + _CHUNK] = (
                (tested > ratio * upper) | ((tested > ratio * middle) & out) | fog
            )
        new = rows[found]
        if not len(new):
            break
        flagged[new] = True
        # the next pass re-tests the candidates near the points just flagged
        nearby = np.zeros(n, dtype=bool)
        for start in range(0, len(new), _CHUNK):
            nearby[near(new[start : start + _CHUNK]).ravel()] = True
        rows = candidates[nearby[candidates] & ~flagged[candidates]]
    return flagged


def _spread(points, near) -> np.ndarray:
    """Per row of ``near`` (m, c) indices, the smallest eigenvalue of those points' covariance
    over the sum of its eigenvalues: near 0 for points on a plane, 1/3 for points filling a
    ball evenly."""
    if not len(near):
        return np.zeros(0)
    group = points[near]
    group = group - group.mean(axis=1, keepdims=True)
    eigenvalues = np.linalg.eigvalsh(np.einsum("mki,mkj->mij", group, group))
    return eigenvalues[:, 0] / np.maximum(eigenvalues.sum(axis=1), 1e-300)


def _local_spacing(near, distance, flagged) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``near`` (a point's context, self left out), the LOCAL_PERCENTILE and the
    median of the k-th neighbour distances of the points not flagged (the lower rank where the
    percentile falls between two); +inf when all of them are."""
    values = distance[near]
    values[flagged[near]] = np.inf
    ordered = np.sort(values, axis=1)
    top = np.maximum(np.isfinite(ordered).sum(axis=1) - 1, 0)
    rows = np.arange(len(ordered))
    upper = ordered[rows, (top * LOCAL_PERCENTILE // 100).astype(np.intp)]
    return upper, ordered[rows, top // 2]
