"""The Laplace graph of Algorithm 1: k nearest neighbours, symmetrised, as a sparse adjacency."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree


class LaplaceGraph(NamedTuple):
    """A symmetric k-NN graph.

    adjacency : (n, n) CSR, data = Euclidean edge length, sorted column indices per row.
    edge_length : float, mean distance from a point to its k nearest neighbours (the cloud's unit).
    """

    adjacency: sp.csr_matrix
    edge_length: float


def laplace_graph(
    points: np.ndarray, *, k: int = 6, knn: tuple[np.ndarray, np.ndarray] | None = None
) -> LaplaceGraph:
    """Connect each point to its k nearest neighbours and symmetrise (i~j if either lists the other).

    points : (n, 3) float, n > k.
    knn : optional (distances, indices), each (n, >k), of a k-d tree query that put every
        point first in its own row (``cKDTree.query`` does); computed when not given.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    n = len(points)
    if n <= k:
        raise ValueError(f"need more than k={k} points for a {k}-NN graph, got {n}")
    if knn is None:
        knn = cKDTree(points).query(points, k=k + 1, workers=-1)
    dist, idx = knn[0][:, 1 : k + 1], knn[1][:, 1 : k + 1]
    rows = np.repeat(np.arange(n), k)
    directed = sp.csr_matrix((dist.ravel(), (rows, idx.ravel())), shape=(n, n))
    adjacency = directed.maximum(directed.T).tocsr()
    adjacency.sort_indices()
    return LaplaceGraph(adjacency, float(dist.mean()))
