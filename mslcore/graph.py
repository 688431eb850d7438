"""The Laplace graph of Algorithm 1: k nearest neighbours, symmetrised, as a sparse adjacency."""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from mslcore.bounds import bounds

#: Above this many times ``cell_k``, the mean number of points in the cell of a point (the
#: sum of squared cell counts over n) reads as a crowded grid, and ``knn_query`` asks a k-d
#: tree. Well-spread clouds read 0.4-1.2 (generated parts, scans, a 32-fold density ramp);
#: at 20 the grid already took 1.8 times as long as the tree (BENCHMARKS.md, "A far stray").
GRID_CROWDING = 8.0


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
    index_type = np.int32 if 2 * n * k < 2**31 else np.int64
    edges = _gather_edges(dist, idx, index_type(0))  # views: the kernel reads strided rows
    indptr, indices, data = _merge_rows(*edges)
    adjacency = sp.csr_matrix((data, indices, indptr), shape=(n, n))
    adjacency.has_sorted_indices = True
    return LaplaceGraph(adjacency, float(dist.mean()))


@nb.njit(cache=True)
def _gather_edges(dist, index, like):
    """Every listed edge from both of its ends: row i holds (j, d) for each j it lists and
    (j, d) for each j that lists it. ``like``: a scalar of the integer type the columns are
    stored in (int32 where the edges allow). Returns (starts (n + 1,), columns, lengths), each
    row's entries unsorted."""
    n, k = index.shape
    starts = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        starts[i + 1] += k
        for c in range(k):
            starts[index[i, c] + 1] += 1
    for i in range(n):
        starts[i + 1] += starts[i]
    fill = starts[:-1].copy()
    columns = np.empty(starts[n], dtype=type(like))
    lengths = np.empty(starts[n])
    for i in range(n):
        for c in range(k):
            j, d = index[i, c], dist[i, c]
            columns[fill[i]], lengths[fill[i]] = j, d
            fill[i] += 1
            columns[fill[j]], lengths[fill[j]] = i, d
            fill[j] += 1
    return starts, columns, lengths


@nb.njit(cache=True, parallel=True)
def _merge_rows(starts, columns, lengths):
    """CSR of the symmetric graph, as scipy's ``directed.maximum(directed.T)`` gives it:
    each row's columns ascending, an edge listed from both ends once (the longer length),
    edges of length 0 (coincident points) left out, as scipy's binary operations drop zeros."""
    n = len(starts) - 1
    kept = np.zeros(n + 1, dtype=np.int64)
    for i in nb.prange(n):
        a, b = starts[i], starts[i + 1]
        for e in range(a + 1, b):  # insertion sort by column (rows are short)
            c, d = columns[e], lengths[e]
            q = e
            while q > a and columns[q - 1] > c:
                columns[q], lengths[q] = columns[q - 1], lengths[q - 1]
                q -= 1
            columns[q], lengths[q] = c, d
        w = a
        for e in range(a, b):
            if w > a and columns[w - 1] == columns[e]:
                lengths[w - 1] = max(lengths[w - 1], lengths[e])
            else:
                columns[w], lengths[w] = columns[e], lengths[e]
                w += 1
        out = a
        for e in range(a, w):
            if lengths[e] != 0.0:
                columns[out], lengths[out] = columns[e], lengths[e]
                out += 1
        kept[i + 1] = out - a
    for i in range(n):
        kept[i + 1] += kept[i]
    indices = np.empty(kept[n], dtype=columns.dtype)
    data = np.empty(kept[n])
    for i in nb.prange(n):
        a, m = starts[i], kept[i + 1] - kept[i]
        indices[kept[i] : kept[i] + m] = columns[a : a + m]
        data[kept[i] : kept[i] + m] = lengths[a : a + m]
    return kept.astype(columns.dtype), indices, data


def knn_query(
    points: np.ndarray, k: int, *, cell_k: int | None = None, rows: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest neighbours of every point (itself first), as
    ``cKDTree(points).query(points, k)`` returns them: (n, k) float64 distances, ascending, and
    (n, k) int64 indices; with ``rows`` ((m,) int), of those points only: (m, k) each.

    A uniform grid of cells about as wide as the ``cell_k``-th neighbour's distance (default:
    the k-th), searched shell by shell around each point's cell until no closer point can
    remain. Equal distances keep the order in which the shells visit their points
    (deterministic, whatever the thread count), where the k-d tree's order is its own; nothing
    else differs. The visiting order depends on the cells only, so a query for more neighbours
    with the same ``cell_k`` returns the smaller query's answer, ties included, in its first
    columns: one query can serve two consumers.

    The cells are sized for points spread over the faces of their bounding box. Where they are
    not (a stray point far off a part stretches the box, two parts lie far apart), the points
    crowd into a few cells and every query would read most of the cloud; then the answer comes
    from a k-d tree (whose order of equal distances is its own), in about the time the grid
    takes on a well-spread cloud.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    n = len(points)
    if not 1 <= k <= n:
        raise ValueError(f"k must be in 1..{n}, got {k}")
    cell_k = k if cell_k is None else cell_k
    if not 1 <= cell_k <= n:
        raise ValueError(f"cell_k must be in 1..{n}, got {cell_k}")
    low, high = bounds(points)
    span = np.maximum(high - low, 1e-12)
    # cells about as wide as the k-th neighbour's distance on a surface sampling (n points over
    # the box's faces), and never more cells than 8 n
    area = span[0] * span[1] + span[1] * span[2] + span[0] * span[2]
    cell = max(0.7 * np.sqrt(cell_k * area / n), float(np.prod(span) / (8 * n)) ** (1 / 3), 1e-12)
    dims = np.minimum((span / cell).astype(np.int64) + 1, 1 << 20)
    coords = np.minimum(((points - low) / cell).astype(np.int64), dims - 1)
    ids = (coords[:, 0] * dims[1] + coords[:, 1]) * dims[2] + coords[:, 2]
    counts = np.bincount(ids, minlength=int(np.prod(dims)))
    queries = points if rows is None else points[rows]
    if float(counts @ counts) > GRID_CROWDING * cell_k * n:
        return _tree_query(points, k, queries)
    order = np.argsort(ids, kind="stable")
    start = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=start[1:])
    by_cell = points[order]  # each cell's points side by side: candidates read in sequence
    dist = np.empty((len(queries), k))  # numpy's arrays get huge pages: fewer first touches
    index = np.empty((len(queries), k), dtype=np.int64)
    cells = coords if rows is None else coords[rows]
    _grid_knn(queries, low, cell, dims, cells, start, order, by_cell, dist, index)
    return dist, index


def _tree_query(points: np.ndarray, k: int, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``knn_query`` from a k-d tree (sliding midpoints: built in half the time)."""
    dist, index = cKDTree(points, balanced_tree=False).query(
        queries, k=[*range(1, k + 1)], workers=-1
    )
    return dist, index.astype(np.int64, copy=False)


def knn_subset(
    points: np.ndarray, knn: tuple[np.ndarray, np.ndarray], kept: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """The k-NN of a subset of a cloud among itself, from the whole cloud's k-NN: what
    ``knn_query(points, k, cell_k=k)`` answers, without a query where it can be helped, and in
    the whole cloud's arrays (no second k-NN in memory).

    Parameters
    ----------
    points : (m, 3) float
        The subset's points (the cloud's points ``kept``, in that order).
    knn : (distances, indices), (n, >= k) each
        The whole cloud's k-NN (``knn_query``'s, itself first). Overwritten: the answer is
        their first m rows' first k columns.
    kept : (m,) int
        The cloud's points in the subset, increasing.
    k : int
        Neighbours per point, 1 <= k <= m.

    Returns
    -------
    (m, k) float64 distances, (m, k) int64 indices into ``points``
        Each point's neighbours in the cloud, less the points left out, renumbered; a point
        left with fewer than k of them (it lost more than the spare columns) is queried
        again among the subset. The same nearest sets, so the same answers but for the order
        of equal distances.
    """
    kept = np.asarray(kept, dtype=np.int64)
    distances, indices = knn
    if not (np.diff(kept) > 0).all():
        raise ValueError("kept must be increasing")
    position = np.full(len(distances), -1, dtype=np.int64)
    position[kept] = np.arange(len(kept))
    short = np.empty(len(kept), dtype=np.bool_)
    _keep_neighbours(distances, indices, kept, position, k, short)
    dist, index = distances[: len(kept), :k], indices[: len(kept), :k]
    if short.any():
        again = np.flatnonzero(short)
        dist[again], index[again] = knn_query(points, k, cell_k=k, rows=again)
    return dist, index


@nb.njit(cache=True)
def _keep_neighbours(distances, indices, kept, position, k, short):
    """Row r of ``distances``, ``indices`` becomes point kept[r]'s first k neighbours that
    are kept (renumbered); ``short[r]``: it has fewer. In place, rows in increasing order:
    row r reads row kept[r] >= r, and what it overwrites was read already (by the row r' <= r
    with kept[r'] = r, if any). A sequential loop, so that this holds."""
    for r in range(len(kept)):
        row = kept[r]
        found = 0
        for c in range(indices.shape[1]):  # column c is read before column found <= c is written
            j = position[indices[row, c]]
            if j >= 0:
                distances[r, found] = distances[row, c]
                indices[r, found] = j
                found += 1
                if found == k:
                    break
        short[r] = found < k


@nb.njit(cache=True, parallel=True)
def _grid_knn(points, low, cell, dims, coords, start, members, by_cell, dist, index):
    """Fill ``dist``, ``index`` (n, k) (see ``knn_query``)."""
    n, k = dist.shape
    n_blocks = min(n, 64)
    block = (n + n_blocks - 1) // n_blocks
    for b in nb.prange(n_blocks):
        best = np.empty(k)  # squared distances, ascending
        which = np.empty(k, dtype=np.int64)
        previous = -1  # the row before, in this block: its k-th distance bounds this row's
        for i in range(b * block, min(n, (b + 1) * block)):
            x, y, z = points[i, 0], points[i, 1], points[i, 2]
            # the previous row's k nearest lie within its k-th distance plus the step between
            # the two (triangle inequality), so this row's k nearest lie within that too: no
            # point beyond it can be among them, and none is ranked (consecutive rows are close
            # in a spatial order, so the bound is tight and most candidates are passed over)
            bound = np.inf
            if previous >= 0:
                px = x - points[previous, 0]
                py = y - points[previous, 1]
                pz = z - points[previous, 2]
                reach_k = np.sqrt(best[k - 1]) + np.sqrt(px * px + py * py + pz * pz)
                bound = reach_k * reach_k * (1.0 + 1e-9) + 1e-300
            ci, cj, ck = coords[i, 0], coords[i, 1], coords[i, 2]
            # distance from the point to its own cell's nearest face: shell L then holds
            # every point within L cells' width plus this margin
            margin = min(
                x - low[0] - ci * cell,
                (ci + 1) * cell - (x - low[0]),
                y - low[1] - cj * cell,
                (cj + 1) * cell - (y - low[1]),
                z - low[2] - ck * cell,
                (ck + 1) * cell - (z - low[2]),
            )
            margin = max(margin, 0.0)
            found = 0
            shell = 0
            while True:
                # only the shell's cells inside the grid, its caps alone where the rest of a
                # row lies inside the shell: a point far from the others (a stray cluster
                # along a long, thin grid) needs many shells, and a loop over every cell of
                # each, in the grid or not, would cost their count to the third power
                j_caps = cj - shell >= 0 or cj + shell < dims[1]
                k_caps = ck - shell >= 0 or ck + shell < dims[2]
                low_i, high_i = max(ci - shell, 0), min(ci + shell, dims[0] - 1)
                low_j, high_j = max(cj - shell, 0), min(cj + shell, dims[1] - 1)
                low_k, high_k = max(ck - shell, 0), min(ck + shell, dims[2] - 1)
                caps = max(2 * shell, 1)
                i_all = j_caps or k_caps
                for gi in range(low_i if i_all else ci - shell, high_i + 1, 1 if i_all else caps):
                    if gi < low_i:
                        continue
                    i_edge = abs(gi - ci) == shell
                    j_all = i_edge or k_caps
                    for gj in range(
                        low_j if j_all else cj - shell, high_j + 1, 1 if j_all else caps
                    ):
                        if gj < low_j:
                            continue
                        k_all = i_edge or abs(gj - cj) == shell
                        for gk in range(
                            low_k if k_all else ck - shell, high_k + 1, 1 if k_all else caps
                        ):
                            if gk < low_k:
                                continue
                            c = (gi * dims[1] + gj) * dims[2] + gk
                            for e in range(start[c], start[c + 1]):
                                dx = x - by_cell[e, 0]
                                dy = y - by_cell[e, 1]
                                dz = z - by_cell[e, 2]
                                d = dx * dx + dy * dy + dz * dz
                                if d > bound:
                                    continue
                                j = members[e]
                                if found < k:
                                    q = found
                                    found += 1
                                elif d < best[k - 1]:
                                    q = k - 1
                                else:
                                    continue
                                while q > 0 and best[q - 1] > d:
                                    best[q] = best[q - 1]
                                    which[q] = which[q - 1]
                                    q -= 1
                                best[q] = d
                                which[q] = j
                reach = shell * cell + margin
                outside = (
                    ci - shell <= 0
                    and cj - shell <= 0
                    and ck - shell <= 0
                    and ci + shell >= dims[0] - 1
                    and cj + shell >= dims[1] - 1
                    and ck + shell >= dims[2] - 1
                )
                if outside or (found == k and best[k - 1] <= reach * reach):
                    break
                shell += 1
            for q in range(k):
                dist[i, q] = np.sqrt(best[q])
                index[i, q] = which[q]
            previous = i
