"""Sharp points to chains of nodes on the band's centre line (steps 1-3 of ``trace_curves``).

``mslcore.curves`` traces the sharp points of a detection; this module takes them as far as
chains, in the spacing unit h and with array operations throughout:

1. **Centre line** (``contract``). The sharp band, about 2 h wide, is contracted onto its centre
   line: each sharp point moves onto the principal line of its sharpness-weighted
   neighbourhood (a few rounds, fixed neighbours), then, where its neighbourhood's normals fall
   into two faces, onto the intersection of the two planes fitted to them (the edge itself: the
   band's centroid of a convex edge lies inside the solid).
2. **Nodes** (``make_nodes``, ``small_loops``). The contracted points are thinned to nodes about
   h apart (Poisson disk); every sharp point is explained by its nearest node. Small rings of
   nodes that a circle fits (a hole a few h across, too tight to chain) are circles from here on.
3. **Chains** (``tangents``, ``links``, ``walk_chains``, ``split_turns``). Each node with a clear
   tangent (read over ten nodes, or over its six nearest where the wider neighbourhood bends or
   takes in an edge beside it) links to its nearest node ahead and behind (within a cone of its
   tangent); mutual links form chains (open or closed), cut where they turn sharply. Nodes
   without a clear tangent are where curves meet.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange
from scipy.spatial import cKDTree

from mslcore.curve_ends import components
from mslcore.curve_fit import circle, fit_arc

__all__ = [
    "contract",
    "links",
    "make_nodes",
    "small_loops",
    "split_turns",
    "tangents",
    "walk_chains",
]

CONTRACTION_RADIUS = 2.5  # h
CONTRACTION_ROUNDS = 3
POWER_STEPS = 24  # power-iteration steps for a neighbourhood's principal line
EDGE_K = 32  # neighbours whose normals and positions give the two planes of an edge
EDGE_RADIUS = 3.5  # h
EDGE_MIN = 2  # points of each face, at least
EDGE_ANGLE = 20.0  # degrees between the two planes, at least, for their line to be trusted
EDGE_REACH = 1.5  # h: a point moves onto the edge line when that is at most this far
CHUNK = 65_536  # sharp points per batch of the contraction
NODE_SPACING = 0.7  # h between nodes
TANGENT_K = 10  # nodes whose principal line is a node's tangent
TANGENT_RADIUS = 3.5  # h
SMALL_K = 6  # nodes of the smaller neighbourhood a tangent is also read from
SMALL_RADIUS = 2.0  # h
LINEAR_RATIO = 0.08  # second over first eigenvalue of a neighbourhood that is a line, at most
LINK_K = 8  # nearest nodes a node picks its neighbours ahead and behind from
LINK_RADIUS = 4.0  # h: the next node along a curve is 1-2 h away, 3-4 h where detection is sparse
LINK_CONE = 0.7  # cos of the half-angle of the cone a node looks for its neighbours in
LOOP_LINK = 2.5  # h: nodes this close belong to one group when small loops are sought
LOOP_SIZE = 8.0  # h: a small loop is at most this wide
LOOP_NODES = 8  # nodes of a small loop, at least
LOOP_TOLERANCE = 0.5  # h: RMS deviation up to which a small loop is a circle
TURN_SPAN = 2  # nodes either side over which a chain's turning angle is measured


def contract(P, weight, normals, h: float) -> np.ndarray:
    """(m, 3) the sharp points moved onto the band's centre line, then onto the edge; in
    chunks of CHUNK points, so memory stays flat however many sharp points there are.

    ``P`` (m, 3) are the sharp points, ``weight`` (m,) their sharpness, ``normals`` (m, 3)
    their (unoriented) normals."""
    m, k = len(P), min(EDGE_K, len(P))
    dist, nbr = cKDTree(P).query(P, k=k, distance_upper_bound=EDGE_RADIUS * h, workers=-1)
    dist, nbr = dist.reshape(m, k), nbr.reshape(m, k)
    valid = nbr < m
    nbr = np.where(valid, nbr, np.arange(m)[:, None])
    X, moved = P.copy(), np.empty_like(P)
    for _ in range(CONTRACTION_ROUNDS):
        _contract_round(X, nbr, dist, weight, CONTRACTION_RADIUS * h, moved)
        X, moved = moved, X
    for rows in _chunks(m):
        X[rows] = _onto_edge(P, normals, h, X[rows], nbr[rows], valid[rows], rows)
    return X


def _onto_edge(P, normals, h, X, nbr, valid, rows) -> np.ndarray:
    """Move contracted points ``X`` (the sharp points ``rows``, their neighbours ``nbr``)
    onto the line where the two planes of their neighbourhood's faces meet, where the
    normals split into two faces at an angle that locates the line."""
    N = normals[nbr]  # (c, k, 3) unoriented
    # two-means of the unoriented normals, from the point's own normal and the neighbour's
    # normal least like it
    first = normals[rows]
    alike = np.abs(np.einsum("mkd,md->mk", N, first))
    second = N[np.arange(len(X)), np.argmin(np.where(valid, alike, np.inf), axis=1)]
    centres = [first, second]
    for _ in range(3):
        sims = [np.einsum("mkd,md->mk", N, c) for c in centres]
        side = np.abs(sims[0]) >= np.abs(sims[1])
        centres = []
        for face, sim in ((side, sims[0]), (~side, sims[1])):
            n = np.einsum("mk,mkd->md", (face & valid) * np.sign(sim), N)
            centres.append(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300))
    offsets, counts = [], []
    for face, n in zip((side, ~side), centres):
        member = (face & valid).astype(np.float64)
        counts.append(member.sum(axis=1))
        centre = np.einsum("mk,mkd->md", member, P[nbr]) / np.maximum(counts[-1], 1)[:, None]
        offsets.append(np.einsum("md,md->m", n, X - centre))  # signed distance to the plane
    nA, nB = centres
    cos_ab = np.einsum("md,md->m", nA, nB)
    ok = (np.minimum(*counts) >= EDGE_MIN) & (np.abs(cos_ab) < np.cos(np.radians(EDGE_ANGLE)))
    # the nearest point of both planes: X - a nA - b nB with [[1, c], [c, 1]] (a, b) = offsets
    det = np.where(ok, 1.0 - cos_ab**2, 1.0)
    a = (offsets[0] - cos_ab * offsets[1]) / det
    b = (offsets[1] - cos_ab * offsets[0]) / det
    moved = X - a[:, None] * nA - b[:, None] * nB
    ok &= np.linalg.norm(moved - X, axis=1) <= EDGE_REACH * h
    return np.where(ok[:, None], moved, X)


def make_nodes(X, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Nodes about NODE_SPACING h apart (the mean of the contracted points each explains),
    and every sharp point's node."""
    from mslcore.simplify import simplify

    kept = simplify(X, target_points=None, spacing=NODE_SPACING * h)
    owner = kept.representative
    count = np.bincount(owner, minlength=len(kept.indices)).astype(np.float64)
    nodes = np.stack([np.bincount(owner, X[:, d], minlength=len(count)) for d in range(3)], axis=1)
    return nodes / count[:, None], owner


def small_loops(nodes, owner, P, h: float) -> tuple[list[np.ndarray], np.ndarray]:
    """Rings of nodes too tight to chain (a hole a few h across): each group of nodes,
    linked up to LOOP_LINK h, at most LOOP_SIZE h across and at least LOOP_NODES strong,
    that a circle fits. Their nodes move onto the circle through the sharp points they
    explain (the contraction pulls a tight ring's nodes inwards). Returns the rings'
    node ids in order around them, and (q,) bool: the nodes they take."""
    tol = LOOP_TOLERANCE * h
    taken = np.zeros(len(nodes), dtype=bool)
    pairs = cKDTree(nodes).query_pairs(LOOP_LINK * h, output_type="ndarray")
    group = components(len(nodes), pairs)
    order = np.argsort(group, kind="stable")
    bounds = np.flatnonzero(np.diff(group[order])) + 1
    loops = []
    for ids in np.split(order, bounds):
        if len(ids) < LOOP_NODES or np.ptp(nodes[ids], axis=0).max() > LOOP_SIZE * h:
            continue
        Y = nodes[ids]
        centre = Y.mean(axis=0)
        vt = np.linalg.svd(Y - centre, full_matrices=False)[2]
        if len(vt) < 3:
            continue
        D = Y - centre
        ids = ids[np.argsort(np.arctan2(D @ vt[1], D @ vt[0]))]
        if fit_arc(nodes[ids], slice(0, len(ids)), centre, vt, True, tol, h) is None:
            continue
        fitted = circle(P[np.isin(owner, ids)])
        if fitted is not None:
            c, normal, radius = fitted
            D = nodes[ids] - c
            D -= np.outer(D @ normal, normal)
            nodes[ids] = c + radius * D / np.maximum(np.linalg.norm(D, axis=1), 1e-300)[:, None]
        loops.append(ids)
        taken[ids] = True
    return loops, taken


def tangents(nodes, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(q, 3) unit tangents and (q,) bool: the node's neighbourhood is a line.

    The neighbourhood is read at two scales: TANGENT_K nodes within TANGENT_RADIUS, and
    the nearest SMALL_K of them within SMALL_RADIUS, which still look like a line where
    the wider one bends (a hole a few h across) or takes in a parallel edge close by."""
    k = min(TANGENT_K, len(nodes))
    dist, nbr = cKDTree(nodes).query(nodes, k=k, distance_upper_bound=TANGENT_RADIUS * h)
    dist, nbr = dist.reshape(len(nodes), k), nbr.reshape(len(nodes), k)
    valid = nbr < len(nodes)
    nbr = np.where(valid, nbr, np.arange(len(nodes))[:, None])
    Y = nodes[nbr]
    tangent, linear = None, None
    for w in (valid, valid & (np.arange(k) < SMALL_K) & (dist <= SMALL_RADIUS * h)):
        w = w.astype(np.float64)
        centre = np.einsum("qk,qkd->qd", w, Y) / w.sum(axis=1, keepdims=True)
        D = Y - centre[:, None, :]
        values, vectors = np.linalg.eigh(np.einsum("qk,qki,qkj->qij", w, D, D))
        line = (values[:, 1] <= LINEAR_RATIO * values[:, 2]) & (w.sum(axis=1) >= 3)
        if tangent is None:
            tangent, linear = vectors[:, :, 2], line
        else:
            tangent = np.where((line & ~linear)[:, None], vectors[:, :, 2], tangent)
            linear = linear | line
    return tangent, linear


def links(nodes, tangent, linear, h: float, cos_corner: float) -> np.ndarray:
    """(q, 2) int64 the mutual ahead/behind neighbours of each linear node, -1 for none."""
    q = len(nodes)
    k = min(LINK_K + 1, q)
    dist, nbr = cKDTree(nodes).query(nodes, k=k, distance_upper_bound=LINK_RADIUS * h)
    dist, nbr = dist.reshape(q, k)[:, 1:], nbr.reshape(q, k)[:, 1:]
    valid = nbr < q
    nbr = np.where(valid, nbr, 0)
    step = nodes[nbr] - nodes[:, None, :]
    along = np.einsum("qkd,qd->qk", step, tangent) / np.maximum(dist, 1e-300)
    aligned = np.abs(np.einsum("qkd,qd->qk", tangent[nbr], tangent)) >= cos_corner
    ok = valid & linear[nbr] & linear[:, None] & aligned
    choice = np.full((q, 2), -1, dtype=np.int64)
    for side, cone in enumerate((along >= LINK_CONE, along <= -LINK_CONE)):
        candidate = np.where(ok & cone, dist, np.inf)
        best = np.argmin(candidate, axis=1)
        found = np.isfinite(candidate[np.arange(q), best])
        choice[found, side] = nbr[found, best[found]]
    # keep a link only when the other node chose this one too
    rows = np.arange(q)[:, None]
    partner = np.where(choice >= 0, choice, 0)
    mutual = (choice >= 0) & ((choice[partner, 0] == rows) | (choice[partner, 1] == rows))
    return np.where(mutual, choice, -1)


def split_turns(nodes, chain, closed, cos_corner: float) -> list[tuple[np.ndarray, bool]]:
    """A chain cut where its direction turns by more than the corner angle (at the sharpest
    node of each run of turning nodes); a cut loop opens at its first cut."""
    n, s = len(chain), TURN_SPAN
    if n < 2 * s + 1:
        return [(chain, closed)]
    Y = nodes[chain]
    idx = np.arange(n)
    if closed:
        back, ahead = Y[(idx - s) % n], Y[(idx + s) % n]
        inner = np.ones(n, dtype=bool)
    else:
        back, ahead = Y[np.maximum(idx - s, 0)], Y[np.minimum(idx + s, n - 1)]
        inner = (idx >= s) & (idx < n - s)
    a, b = Y - back, ahead - Y
    cos = np.einsum("nd,nd->n", a, b) / np.maximum(
        np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300
    )
    turning = inner & (cos < cos_corner)
    if not turning.any():
        return [(chain, closed)]
    cuts = []
    for run in _runs(turning, closed):
        cuts.append(run[np.argmin(cos[run])])
    cuts = sorted(cuts)
    if closed:
        rolled = np.roll(chain, -cuts[0])
        cuts = [c - cuts[0] for c in cuts] + [n]
        return [(np.append(rolled[a:b], rolled[b % n]), False) for a, b in zip(cuts, cuts[1:])]
    bounds = [0, *cuts, n - 1]
    return [(chain[a : b + 1], False) for a, b in zip(bounds, bounds[1:]) if b > a]


def _chunks(n: int):
    """Slices of at most CHUNK rows covering range(n)."""
    return (slice(start, min(n, start + CHUNK)) for start in range(0, n, CHUNK))


def _runs(mask: np.ndarray, closed: bool) -> list[np.ndarray]:
    """Index runs of True in ``mask`` (wrapping around when ``closed``)."""
    idx = np.flatnonzero(mask)
    if not len(idx):
        return []
    breaks = np.flatnonzero(np.diff(idx) > 1) + 1
    runs = np.split(idx, breaks)
    if closed and len(runs) > 1 and runs[0][0] == 0 and runs[-1][-1] == len(mask) - 1:
        runs = [np.concatenate([runs[-1], runs[0]]), *runs[1:-1]]
    return runs


@njit(cache=True, parallel=True)
def _contract_round(X, nbr, dist, weight, radius, out):
    """One contraction round: every point onto the principal line (power iteration) through
    the weighted centre of its neighbours within ``radius`` (weights: sharpness times a
    Gaussian of the distance)."""
    m, k = nbr.shape
    weights = np.zeros((m, k))  # each neighbour's weight, read again by the covariance pass
    for i in prange(m):
        sw = cx = cy = cz = 0.0
        for t in range(k):
            d = dist[i, t]
            if not d <= radius:
                continue
            j = nbr[i, t]
            w = weight[j] * np.exp(-((d / radius) ** 2))
            weights[i, t] = w
            sw += w
            cx += w * X[j, 0]
            cy += w * X[j, 1]
            cz += w * X[j, 2]
        if not sw > 0.0:
            out[i] = X[i]
            continue
        cx, cy, cz = cx / sw, cy / sw, cz / sw
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        for t in range(k):
            w = weights[i, t]
            if w == 0.0:
                continue
            j = nbr[i, t]
            dx, dy, dz = X[j, 0] - cx, X[j, 1] - cy, X[j, 2] - cz
            a00 += w * dx * dx
            a01 += w * dx * dy
            a02 += w * dx * dz
            a11 += w * dy * dy
            a12 += w * dy * dz
            a22 += w * dz * dz
        # start from the covariance's column of largest diagonal, then power iteration
        if a00 >= a11 and a00 >= a22:
            vx, vy, vz = a00, a01, a02
        elif a11 >= a22:
            vx, vy, vz = a01, a11, a12
        else:
            vx, vy, vz = a02, a12, a22
        for _ in range(POWER_STEPS):
            nx = a00 * vx + a01 * vy + a02 * vz
            ny = a01 * vx + a11 * vy + a12 * vz
            nz = a02 * vx + a12 * vy + a22 * vz
            norm = np.sqrt(nx * nx + ny * ny + nz * nz)
            if not norm > 0.0:
                break
            vx, vy, vz = nx / norm, ny / norm, nz / norm
        norm = np.sqrt(vx * vx + vy * vy + vz * vz)
        if not norm > 0.0:
            out[i, 0], out[i, 1], out[i, 2] = cx, cy, cz
            continue
        vx, vy, vz = vx / norm, vy / norm, vz / norm
        s = (X[i, 0] - cx) * vx + (X[i, 1] - cy) * vy + (X[i, 2] - cz) * vz
        out[i, 0], out[i, 1], out[i, 2] = cx + s * vx, cy + s * vy, cz + s * vz


@njit(cache=True)
def walk_chains(links):
    """Chains of a graph of degree <= 2 given as (q, 2) neighbour ids (-1: none): the node
    order, chain start offsets (c + 1,) and closed flags (c,); open chains first."""
    q = links.shape[0]
    seen = np.zeros(q, dtype=np.bool_)
    order = np.empty(q, dtype=np.int64)
    starts = [0]
    closed = []
    t = 0
    for phase in range(2):
        for s in range(q):
            if seen[s]:
                continue
            degree = (links[s, 0] >= 0) + (links[s, 1] >= 0)
            if phase == 0 and degree == 2:
                continue
            previous, current = -1, s
            is_closed = False
            while True:
                seen[current] = True
                order[t] = current
                t += 1
                nxt = -1
                for side in range(2):
                    cand = links[current, side]
                    if cand >= 0 and cand != previous and not seen[cand]:
                        nxt = cand
                        break
                if nxt < 0:
                    if phase == 1:
                        is_closed = True
                    break
                previous, current = current, nxt
            starts.append(t)
            closed.append(is_closed)
    return order, np.array(starts, dtype=np.int64), np.array(closed, dtype=np.bool_)
