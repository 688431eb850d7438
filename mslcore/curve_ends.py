"""Where chain ends meet: corners ahead of free ends, T-junctions, gaps (``trace_curves``).

The tracer (``mslcore.curves``) first gathers chain ends that lie close together; what is left
are free ends (no partner to continue, no corner). Their ways ahead, the rays out of them
along their last nodes' line, decide the rest: where rays of several ends meet there is a
corner the detection left out (its last h or two are often too weakly detected to chain); a
free end with a corner ahead ends there; a free end with another curve's inner node ahead is
a T-junction; two free ends facing each other continue one another across a gap. Every
distance is in units of the spacing h.

Ends are numbered two per open chain (``2 i`` its start, ``2 i + 1`` its end): ``end_pos``
(e, 3) their tips, ``end_dir`` (e, 3) their unit ways ahead; ``partner`` and ``corner_of`` (e,)
(the end each continues into, the corner each ends at; -1 for none) and ``corners`` (a list
of points) are filled in place.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from mslcore.curve_fit import nearest_to_lines

__all__ = [
    "assemble",
    "components",
    "end_direction",
    "join_gaps",
    "meet_ahead",
    "meet_curves",
    "meeting_point",
    "snap_to_corners",
]

END_NODES = 6  # nodes whose line gives the direction out of a chain end
REACH = 6.0  # h: how far ahead of a chain end its corner (or a T-junction) may lie
MEET_SIDE = 1.0  # h: how far beside a chain end's way ahead its corner may lie
GAP_CONE = 0.9  # cos of the angle up to which ends across a gap face each other
SHORT_GAP = 4.0  # h: up to which a gap is bridged in GAP_CONE alone
GAP_SIDE = 2.5  # h: how far beside a chain end's way ahead the end across a long gap may lie
T_MARGIN = 3  # nodes from a curve's ends within which no other curve ends at it
CLUSTER_RADIUS = 2.5  # h: chain ends and tangent-less nodes this close gather into one meeting


def assemble(nodes, chains, loose, *, h: float, cos_corner: float, gap: float):
    """Join chain ends that continue one another, place corners where ends meet otherwise.

    ``chains`` are (node ids, closed) over the ``nodes`` (q, 3); ``loose`` (q,) bool marks the
    nodes without a clear tangent (where curves meet). Ends and loose nodes within
    CLUSTER_RADIUS h gather: two ends turning by less than ``cos_corner`` continue one another,
    more meet at a corner; then corners ahead of free ends, gaps up to ``gap`` h and T-junctions.
    Returns ([(node ids, closed, (corner at start, corner at end))], corners list).
    """
    open_ids = [i for i, (_, c) in enumerate(chains) if not c]
    if not open_ids:
        return [(c, True, (-1, -1)) for c, _ in chains], []
    # chain ends: position and outward direction
    end_pos, end_dir = [], []
    for i in open_ids:
        chain = chains[i][0]
        for tail in (chain[:END_NODES][::-1], chain[::-1][:END_NODES][::-1]):
            end_pos.append(nodes[tail[-1]])
            end_dir.append(end_direction(nodes[tail]))
    end_pos, end_dir = np.asarray(end_pos), np.asarray(end_dir)
    n_ends = len(end_pos)
    # meetings: ends and tangent-less nodes within CLUSTER_RADIUS of one another
    loose = np.flatnonzero(loose)
    members = np.vstack([end_pos, nodes[loose]])
    pairs = cKDTree(members).query_pairs(CLUSTER_RADIUS * h, output_type="ndarray")
    group = components(len(members), pairs)[:n_ends]
    partner = np.full(n_ends, -1, dtype=np.int64)
    corner_of = np.full(n_ends, -1, dtype=np.int64)
    corners = []
    for g in np.unique(group):
        ends = np.flatnonzero(group == g)
        if len(ends) == 2 and end_dir[ends[0]] @ end_dir[ends[1]] <= -cos_corner:
            if ends[0] // 2 != ends[1] // 2 or len(chains[open_ids[ends[0] // 2]][0]) > 3:
                partner[ends[0]], partner[ends[1]] = ends[1], ends[0]
        elif len(ends) >= 2:
            corner_of[ends] = len(corners)
            corners.append(meeting_point(end_pos[ends], end_dir[ends], h))
    meet_ahead(end_pos, end_dir, partner, corner_of, corners, h, cos_corner)
    snap_to_corners(end_pos, end_dir, partner, corner_of, corners, h)
    join_gaps(end_pos, end_dir, partner, corner_of, h, gap)
    curves = [(c, True, (-1, -1)) for c, closed in chains if closed]
    seen = np.zeros(len(open_ids), dtype=bool)

    def walk(first_end):
        ids, e = [], first_end
        corner_start = corner_of[e]
        while True:
            piece = e // 2
            seen[piece] = True
            chain = chains[open_ids[piece]][0]
            chain = chain if e % 2 == 0 else chain[::-1]
            ids.append(chain if not ids else chain[1:] if chain[0] == ids[-1][-1] else chain)
            out = e ^ 1
            nxt = partner[out]
            if nxt < 0:
                return np.concatenate(ids), False, (corner_start, corner_of[out])
            if seen[nxt // 2]:
                return np.concatenate(ids), True, (-1, -1)
            e = nxt

    for e in range(n_ends):
        if partner[e] < 0 and not seen[e // 2]:
            curves.append(walk(e))
    for piece in np.flatnonzero(~seen):
        if not seen[piece]:
            node_ids, _, _ = walk(2 * piece)
            curves.append((node_ids, True, (-1, -1)))
    return meet_curves(nodes, curves, corners, h), corners


def meet_ahead(end_pos, end_dir, partner, corner_of, corners, h: float, cos_corner: float) -> None:
    """Place a corner where the ways ahead of free ends (no partner, no corner) meet: two
    or more ends whose rays, up to REACH h long, pass within MEET_SIDE h of one another
    and turn into each other (a corner whose last h or two were not detected)."""
    free = np.flatnonzero((partner < 0) & (corner_of < 0))
    if len(free) < 2:
        return
    pairs = cKDTree(end_pos[free]).query_pairs(2 * REACH * h, output_type="ndarray")
    if not len(pairs):
        return
    i, j = free[pairs[:, 0]], free[pairs[:, 1]]
    di, dj = end_dir[i], end_dir[j]
    b = np.einsum("pd,pd->p", di, dj)
    w = end_pos[i] - end_pos[j]
    d, e = np.einsum("pd,pd->p", di, w), np.einsum("pd,pd->p", dj, w)
    # closest points of the two rays, s along i's and t along j's, each in [0, REACH h]
    s = np.clip((b * e - d) / np.maximum(1.0 - b * b, 1e-12), 0.0, REACH * h)
    t = np.clip(e + b * s, 0.0, REACH * h)
    s = np.clip(b * t - d, 0.0, REACH * h)
    gap = np.linalg.norm(w + s[:, None] * di - t[:, None] * dj, axis=1)
    meet = (gap <= MEET_SIDE * h) & (b > -cos_corner) & (i // 2 != j // 2)
    if not meet.any():
        return
    group = components(len(end_pos), np.stack([i[meet], j[meet]], axis=1))
    for g in np.unique(group[np.concatenate([i[meet], j[meet]])]):
        ends = np.flatnonzero(group == g)
        corner_of[ends] = len(corners)
        corners.append(meeting_point(end_pos[ends], end_dir[ends], h))


def snap_to_corners(end_pos, end_dir, partner, corner_of, corners, h: float) -> None:
    """Free ends with a corner ahead, up to REACH h away and within MEET_SIDE h of their
    way ahead, end at that corner (the nearest such)."""
    free = np.flatnonzero((partner < 0) & (corner_of < 0))
    if not len(free) or not corners:
        return
    C = np.asarray(corners)
    dist, near = cKDTree(C).query(end_pos[free], k=min(4, len(C)))
    dist, near = dist.reshape(len(free), -1), near.reshape(len(free), -1)
    for row, e in enumerate(free):
        for r, c in zip(dist[row], near[row]):
            if not r <= REACH * h:
                break
            v = C[c] - end_pos[e]
            along = v @ end_dir[e]
            if along >= -MEET_SIDE * h and np.linalg.norm(v - along * end_dir[e]) <= MEET_SIDE * h:
                corner_of[e] = c
                break


def join_gaps(end_pos, end_dir, partner, corner_of, h: float, gap: float) -> None:
    """Pair free ends (no partner, no corner) that face each other up to ``gap`` h apart,
    nearest first: each end's way ahead points at the other (within GAP_CONE) and, across
    a gap longer than SHORT_GAP h, passes within GAP_SIDE h of it: a long gap is bridged
    only along a straight course."""
    free = np.flatnonzero((partner < 0) & (corner_of < 0))
    if len(free) < 2:
        return
    pairs = cKDTree(end_pos[free]).query_pairs(gap * h, output_type="ndarray")
    if not len(pairs):
        return
    i, j = free[pairs[:, 0]], free[pairs[:, 1]]
    step = end_pos[j] - end_pos[i]
    length = np.maximum(np.linalg.norm(step, axis=1), 1e-300)
    ahead_i = np.einsum("pd,pd->p", end_dir[i], step)
    ahead_j = -np.einsum("pd,pd->p", end_dir[j], step)
    # the offset across the course both ends agree on
    course = end_dir[i] - end_dir[j]
    course /= np.maximum(np.linalg.norm(course, axis=1, keepdims=True), 1e-300)
    along = np.einsum("pd,pd->p", course, step)
    side = np.sqrt(np.maximum(length**2 - along**2, 0.0))
    facing = (
        (ahead_i >= GAP_CONE * length)
        & (ahead_j >= GAP_CONE * length)
        & ((length <= SHORT_GAP * h) | (side <= GAP_SIDE * h))
        & (i // 2 != j // 2)
    )
    for p in np.argsort(np.where(facing, length, np.inf))[: int(facing.sum())]:
        if partner[i[p]] < 0 and partner[j[p]] < 0:
            partner[i[p]], partner[j[p]] = j[p], i[p]


def meet_curves(nodes, curves, corners, h: float) -> list:
    """T-junctions: a free curve end whose way ahead, up to REACH h, passes within
    MEET_SIDE h of another curve's node (one at least T_MARGIN nodes from that curve's
    ends) ends at a new corner there, where that curve is split in two.

    ``curves`` are assembled curves, ``(node ids, closed, (corner at start, corner at end))``
    over the ``nodes`` (q, 3); answers them with the T-junctions made (new corners appended to
    ``corners``)."""
    ends = [
        (i, side)
        for i, (_, closed, at) in enumerate(curves)
        if not closed
        for side in (0, 1)
        if at[side] < 0
    ]
    if not ends:
        return curves
    inner = np.zeros(len(nodes), dtype=bool)
    for ids, closed, _ in curves:
        inner[ids if closed else ids[T_MARGIN : len(ids) - T_MARGIN]] = True
    candidates = np.flatnonzero(inner)
    if not len(candidates):
        return curves
    tree = cKDTree(nodes[candidates])
    hits = []
    for i, side in ends:
        ids = curves[i][0]
        tail = ids[:END_NODES][::-1] if side == 0 else ids[-END_NODES:]
        tip, direction = nodes[tail[-1]], end_direction(nodes[tail])
        near = candidates[tree.query_ball_point(tip, REACH * h)]
        near = near[~np.isin(near, ids)]
        if not len(near):
            continue
        v = nodes[near] - tip
        along = v @ direction
        off = np.linalg.norm(v - along[:, None] * direction, axis=1)
        ok = (along >= 0) & (off <= MEET_SIDE * h)
        if ok.any():
            hits.append((i, side, near[ok][np.argmin(along[ok])], tip, direction))
    curves = list(curves)
    for i, side, node, tip, direction in hits:
        if curves[i][2][side] >= 0:
            continue
        for j, (ids, closed, at) in enumerate(curves):
            k = np.flatnonzero(ids == node)
            if j == i or not len(k):
                continue
            k = int(k[0])
            if not closed and not T_MARGIN <= k < len(ids) - T_MARGIN:
                continue
            around = ids[max(k - 2, 0) : k + 3]
            course = np.linalg.svd(nodes[around] - nodes[around].mean(axis=0))[2][0]
            c = len(corners)
            corners.append(
                meeting_point(np.stack([tip, nodes[node]]), np.stack([direction, course]), h)
            )
            if closed:
                rolled = np.roll(ids, -k)
                curves[j] = (np.append(rolled, rolled[0]), False, (c, c))
            else:
                curves[j] = (ids[: k + 1], False, (at[0], c))
                curves.append((ids[k:], False, (c, at[1])))
            stem = list(curves[i][2])
            stem[side] = c
            curves[i] = (curves[i][0], False, tuple(stem))
            break
    return curves


def end_direction(tail: np.ndarray) -> np.ndarray:
    """Unit direction out of a chain through its last nodes ``tail`` (ending at the tip):
    their principal line, pointing from the first to the tip."""
    centred = tail - tail.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0]
    return axis if (tail[-1] - tail[0]) @ axis >= 0 else -axis


def meeting_point(pos: np.ndarray, direction: np.ndarray, h: float) -> np.ndarray:
    """The point nearest to the lines through the ends along their directions, or the ends'
    mean where those lines do not pin one down near the ends."""
    mean = pos.mean(axis=0)
    x = nearest_to_lines(pos, direction)
    return x if x is not None and np.linalg.norm(x - mean) <= 3.0 * h else mean


def components(n: int, pairs: np.ndarray) -> np.ndarray:
    """(n,) the connected component of each of n items linked by ``pairs`` (p, 2)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph.tocsr(), directed=False)[1]
