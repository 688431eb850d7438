"""Specks: connected groups of detections too small to be a sharp edge.

A sharp edge is a curve: along it the detections form long connected groups over the Laplace
graph. A lone detection or a handful on a smooth surface is noise, and kept it would make an
edge-free part read as having an edge. So a group of fewer than ``min_points`` detections is
dropped from the labels, unless its sharpest point is above ``peak``: the network's
confidence, not the group's size, then says it is real (a short true edge piece between two
corners, or a fragment of a noisy edge). Noise specks sit just above the threshold, so a high
``peak`` lets the size limit be larger, which is what keeps noisy smooth parts clean
(BENCHMARKS.md, "Specks by size and peak"). The probabilities are never changed.

Groups are found over graph edges (2, e) that hold every edge leaving a sharp point
(``scoring.sharp_edges``); tiles' edges are simply concatenated, so groups join across tiles.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from mslcore.scoring import sharp_edges

__all__ = ["drop_specks", "edge_groups", "speck_free"]


def edge_groups(
    sharp: np.ndarray, edges: np.ndarray, sharpness: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the size of its connected group of detections over ``edges`` and the
    highest ``sharpness`` in that group (0 for both where ``sharp`` is False; the peak is 0
    throughout without ``sharpness``). Returns ((n,) int64 sizes, (n,) float32 peaks)."""
    sharp = np.asarray(sharp, dtype=bool)
    sizes = np.zeros(len(sharp), dtype=np.int64)
    peaks = np.zeros(len(sharp), dtype=np.float32)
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
        if sharpness is not None:
            peak = np.zeros(component.max() + 1, dtype=np.float32)
            np.maximum.at(peak, component, np.asarray(sharpness, dtype=np.float32)[index])
            peaks[index] = peak[component]
    return sizes, peaks


def keep_groups(
    sizes: np.ndarray, peaks: np.ndarray, min_points: int, peak: float | None
) -> np.ndarray:
    """The labels from ``edge_groups``' answer: groups of at least ``min_points`` points, and
    smaller ones whose peak is above ``peak`` (None: none of them)."""
    keep = sizes >= max(min_points, 1)
    if peak is not None:
        keep |= (sizes > 0) & (peaks > peak)
    return keep


def speck_free(
    sharp: np.ndarray,
    edges: np.ndarray,
    min_points: int,
    *,
    sharpness: np.ndarray | None = None,
    peak: float | None = None,
) -> np.ndarray:
    """``sharp`` without its specks: connected groups (over ``edges``) of fewer than
    ``min_points`` points whose sharpest point is not above ``peak`` (every small group when
    ``peak`` is None). ``sharpness`` (n,): each point's probability, needed with ``peak``."""
    sharp = np.asarray(sharp, dtype=bool)
    if min_points <= 1:
        return sharp
    if peak is not None and sharpness is None:
        raise ValueError("a speck peak needs the sharpness")
    sizes, peaks = edge_groups(sharp, edges, sharpness if peak is not None else None)
    return keep_groups(sizes, peaks, min_points, peak)


def drop_specks(
    adjacency,
    sharp: np.ndarray,
    min_points: int,
    *,
    sharpness: np.ndarray | None = None,
    peak: float | None = None,
) -> np.ndarray:
    """``speck_free`` over a whole graph ``adjacency`` (CSR)."""
    sharp = np.asarray(sharp, dtype=bool)
    edges = sharp_edges(adjacency, np.flatnonzero(sharp))
    return speck_free(sharp, edges, min_points, sharpness=sharpness, peak=peak)
