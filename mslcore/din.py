"""Discrete intrinsic neighbours (Eq. 3, Algorithm 1) and plain k-NN neighbourhoods.

A DIN neighbourhood of size s grows breadth-first over the Laplace graph, one wavefront at a time,
until it holds at least s points (the centre excluded); the last wavefront is then thinned at
random to exactly s. One walk serves every scale: the scales are thinned in ascending order,
and a scale ending in the same wavefront as a smaller one goes on with its random picks, so
each neighbourhood is the first s entries of the largest (one (n, S) array holds them all, and
a size's set of neighbours does not depend on the other sizes asked for).

Each point carries a key (by default its index; the pipeline passes its index in the input
cloud): a wavefront visits neighbours in key order and the random choices come from a hash of
(seed, centre key), so the result depends on the graph and the keys alone, not on how the
points are numbered or on the thread count. That is what lets a tile of a large cloud, numbered
its own way, find exactly the neighbourhoods the whole cloud would.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree


class Neighbourhood(NamedTuple):
    """Fixed-size neighbourhoods of every point, one per scale.

    indices : (n, s) int32 neighbour indices (the centre excluded).
    levels : (n, s) int8 wavefront of each neighbour (1 = direct graph neighbour; 0 for k-NN).
    padded : (n,) bool, True where the point's connected component holds fewer than s other
        points; its found neighbours are then repeated cyclically to fill the s slots.
    """

    indices: np.ndarray
    levels: np.ndarray
    padded: np.ndarray


@nb.njit(cache=True, inline="always")
def _mix(a: np.uint64) -> np.uint64:
    """splitmix64 finaliser: a well-spread 64-bit hash."""
    a = (a ^ (a >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    a = (a ^ (a >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return a ^ (a >> np.uint64(31))


@nb.njit(cache=True, parallel=True)
def _sort_rows_by_key(indptr, indices, keys):
    """Each CSR row's column indices ordered by the columns' keys (in place; rows are short)."""
    n = indptr.shape[0] - 1
    for u in nb.prange(n):
        for e in range(indptr[u] + 1, indptr[u + 1]):
            v = indices[e]
            q = e
            while q > indptr[u] and keys[indices[q - 1]] > keys[v]:
                indices[q] = indices[q - 1]
                q -= 1
            indices[q] = v


@nb.njit(cache=True, parallel=True)
def _din_kernel(indptr, indices, keys, scales, seed, n_blocks, stamps, out_idx, out_lvl):
    """Fill ``out_idx``, ``out_lvl`` (n_centres, scales[-1]) in n_blocks blocks of centres:
    each centre's largest neighbourhood, whose first s entries are its neighbourhood of size
    s for every s in ``scales`` (ascending). ``stamps`` (threads, n) int32 all -1, one row of
    visit marks per thread (a mark is the centre's index, so a row needs no reset between
    centres). Returns (n_centres,) bool, padded."""
    n_centres = out_idx.shape[0]
    n_scales = scales.shape[0]
    max_scale = scales[n_scales - 1]
    cap = 8 * max_scale + 64
    padded = np.zeros(n_centres, dtype=np.bool_)
    block = (n_centres + n_blocks - 1) // n_blocks
    for b in nb.prange(n_blocks):
        stamp = stamps[nb.get_thread_id()]
        order = np.empty(cap, dtype=np.int32)
        level = np.empty(cap, dtype=np.int8)
        level_end = np.empty(cap, dtype=np.int64)
        for i in range(b * block, min(n_centres, (b + 1) * block)):
            # breadth-first wavefronts; order[0] is the centre
            stamp[i] = i
            order[0] = i
            level[0] = 0
            count = 1
            start = 0
            n_levels = 0
            while count - 1 < max_scale and start < count:
                end = count
                lv = level[start] + 1
                lv8 = min(lv, 127)
                for q in range(start, end):
                    u = order[q]
                    for e in range(indptr[u], indptr[u + 1]):
                        if count < cap:
                            # without a branch on whether v is new (unpredictable): v is
                            # written in the next slot either way, and the slot kept if it is
                            v = indices[e]
                            fresh = stamp[v] != i
                            order[count] = v
                            level[count] = lv8
                            stamp[v] = i
                            count += fresh
                level_end[n_levels] = count
                n_levels += 1
                start = end
            found = count - 1
            # Thin each scale's last wavefront by a partial Fisher-Yates shuffle of its slots,
            # scales ascending. A scale that ends in the same wavefront as the one before goes
            # on with that shuffle (the same random draws), so the smaller scale's picks stay
            # in front: every neighbourhood is the first s entries of the largest.
            h0 = _mix(np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(keys[i]))
            h = h0
            shuffled_lv, shuffled = -1, 0
            for si in range(n_scales):
                s = scales[si]
                if found < s:
                    padded[i] = True
                    break
                # first wavefront whose end reaches s (+1 for the centre)
                lv = 0
                while level_end[lv] - 1 < s:
                    lv += 1
                first = level_end[lv - 1] if lv > 0 else 1
                m = level_end[lv] - first
                need = s - (first - 1)
                if lv != shuffled_lv:
                    h, shuffled_lv, shuffled = h0, lv, 0
                for t in range(shuffled, need):
                    h = _mix(h + np.uint64(t))
                    j = first + t + np.int64(h % np.uint64(m - t))
                    tmp_o = order[first + t]
                    order[first + t] = order[j]
                    order[j] = tmp_o
                    tmp_l = level[first + t]
                    level[first + t] = level[j]
                    level[j] = tmp_l
                shuffled = need
            for t in range(max_scale):  # past what was found, the found ones again, cyclically
                q = 1 + t if t < found else (1 + (t % found) if found > 0 else 0)
                out_idx[i, t] = order[q]
                out_lvl[i, t] = level[q]
    return padded


def din_neighbourhoods(
    adjacency: sp.csr_matrix,
    scales: tuple[int, ...] = (40, 64, 96),
    *,
    seed: int = 0,
    keys: np.ndarray | None = None,
    centres: int | None = None,
) -> list[Neighbourhood]:
    """DIN neighbourhoods of every point at each scale, by wavefront expansion (Eq. 3).

    adjacency : (n, n) sparse symmetric graph (e.g. ``laplace_graph(points).adjacency``).
    scales : neighbourhood sizes, centre excluded.
    seed : seeds the random thinning of the last wavefront.
    keys : (n,) distinct non-negative ints, one per point (default: 0..n-1): the order in which
        a wavefront visits a point's neighbours and the seed of its thinning. Two graphs that
        agree on a point's surroundings and keys give that point the same neighbourhoods.
    centres : only points ``0 .. centres - 1`` get neighbourhoods (a tile's core: its halo
        points are walked through, never described); default every point. The rows returned
        are those points'.

    Points whose connected component holds fewer than s other points are padded by repeating
    their found neighbours cyclically (``padded`` marks them), so every row has exactly s entries.
    """
    if not scales or any(s < 1 for s in scales):
        raise ValueError(f"scales must be positive, got {scales}")
    csr = sp.csr_matrix(adjacency)
    if csr.shape[0] != csr.shape[1]:
        raise ValueError(f"adjacency must be square, got {csr.shape}")
    n = csr.shape[0]
    keys = np.arange(n, dtype=np.int64) if keys is None else np.asarray(keys, dtype=np.int64)
    if keys.shape != (n,) or (n and keys.min() < 0):
        raise ValueError(f"keys must be ({n},) non-negative ints, got {keys.shape}")
    indptr, indices = csr.indptr.astype(np.int64), csr.indices.astype(np.int32)  # copies
    _sort_rows_by_key(indptr, indices, keys)
    ascending = np.unique(np.asarray(scales, dtype=np.int64))
    centres = n if centres is None else int(centres)
    if not 0 <= centres <= n:
        raise ValueError(f"centres must be in 0..{n}, got {centres}")
    n_blocks = max(1, min(64, centres // 256))
    # the large arrays come from numpy, which asks Linux for huge pages: a numba kernel's own
    # arrays are faulted in 4 KB at a time, and a tile's neighbourhoods are about 500 B a point
    stamps = np.full((nb.get_num_threads(), n), -1, dtype=np.int32)
    idx = np.empty((centres, int(ascending[-1])), dtype=np.int32)
    lvl = np.empty_like(idx, dtype=np.int8)
    padded = _din_kernel(indptr, indices, keys, ascending, int(seed), n_blocks, stamps, idx, lvl)
    return [Neighbourhood(idx[:, :s], lvl[:, :s], padded) for s in scales]


def knn_neighbourhoods(
    points: np.ndarray, scales: tuple[int, ...] = (40, 64, 96), *, tree: cKDTree | None = None
) -> list[Neighbourhood]:
    """Euclidean k-NN neighbourhoods at each scale (the ablation of Table X); levels are 0."""
    points = np.asarray(points, dtype=np.float64)
    tree = cKDTree(points) if tree is None else tree
    k = min(max(scales) + 1, len(points))
    _, idx = tree.query(points, k=k, workers=-1)
    largest = max(scales)
    idx = idx[:, 1:][:, np.arange(largest) % (idx.shape[1] - 1)].astype(np.int32)
    levels = np.zeros(idx.shape, dtype=np.int8)
    none_padded = np.zeros(len(points), dtype=bool)
    return [Neighbourhood(idx[:, :s], levels[:, :s], none_padded) for s in scales]
