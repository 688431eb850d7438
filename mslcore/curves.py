"""Sharp points to curves: the feature network as lines, circular arcs, circles and polylines.

``trace_curves`` works on the sharp points of a ``Detection`` only (a few per cent of a cloud),
in the spacing unit h, with array operations throughout (loops run over curves, never points):

1. **Centre line.** The sharp band, about 2 h wide, is contracted onto its centre line: each
   sharp point moves onto the principal line of its sharpness-weighted neighbourhood (a few
   rounds, fixed neighbours), then, where its neighbourhood's normals fall into two faces, onto
   the intersection of the two planes fitted to them (the edge itself: the band's centroid of a
   convex edge lies inside the solid).
2. **Nodes.** The contracted points are thinned to nodes about h apart (Poisson disk); every
   sharp point is explained by its nearest node. Small rings of nodes that a circle fits (a
   hole a few h across, too tight to chain) are circles from here on.
3. **Chains.** Each node with a clear tangent (read over ten nodes, or over its six nearest
   where the wider neighbourhood bends or takes in an edge beside it) links to its nearest
   node ahead and behind (within a cone of its tangent); mutual links form chains (open or
   closed). Nodes without a clear tangent are where curves meet.
4. **Corners and gaps** (``mslcore.curve_ends``). Chains are split where the direction turns
   sharply; chain ends that gather (with the tangent-less nodes between them) are joined when
   two continue one another, and meet at a corner otherwise (three or more ends, or a turn).
   Free ends whose ways ahead meet get a corner there; a free end with a corner just ahead
   ends at it; ends facing each other across a gap are joined; a free end with another curve
   just ahead ends at a T-junction, where that curve is split.
5. **Fits** (``mslcore.curve_fit``). Each curve is fitted as a line, else a circular arc (a
   circle when closed), else kept as a smoothed polyline. Corners where lines end move onto
   the point nearest to those lines; two curves meeting alone at a corner where they turn by
   less than the corner angle are joined; a free end is led on along its way ahead as far as
   points of some sharpness (below the threshold too) go on.

A tiled detection (``Detection.tiles`` > 1) already answers for the whole cloud in input order,
so one trace over all its sharp points gives curves that cross tile borders whole: there is
nothing to stitch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange
from scipy.spatial import cKDTree

from mslcore.curve_ends import (
    END_NODES,
    components,
    end_direction,
    join_gaps,
    meet_ahead,
    meet_curves,
    meeting_point,
    snap_to_corners,
)
from mslcore.curve_fit import circle, fit_arc, fit_piece, nearest_to_lines, tangent_out
from mslcore.errors import InputError, as_points
from mslcore.result import Detection

__all__ = ["Curve", "Curves", "trace_curves"]

KINDS = ("line", "arc", "circle", "polyline")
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
REFINE = 3.0  # h: how far the lines ending at a corner may move it
SUPPORT = 0.5  # of the detection threshold: the sharpness of the points a free end is led on by
SUPPORT_STEP = 0.5  # h
SUPPORT_RADIUS = 1.0  # h
EXTEND = 6.0  # h: how far a free end is led on, at most
CLUSTER_RADIUS = 2.5  # h: chain ends and tangent-less nodes this close gather into one meeting
MIN_CHAIN = 3  # nodes of a chain, at least
TURN_SPAN = 2  # nodes either side over which a chain's turning angle is measured


@dataclass
class Curve:
    """One traced curve.

    points : (m, 3) float64 vertices in order (a closed curve does not repeat its first one):
        a line's two ends, an arc's or circle's samples, a polyline's smoothed nodes.
    closed : whether the curve is a loop.
    kind : "line", "arc", "circle" or "polyline".
    indices : (k,) int64 sorted indices of the input points the curve explains.
    corners : (start, end) indices into ``Curves.corners`` of the corners the curve ends at,
        -1 for a free end (both -1 when closed).
    direction : (3,) unit direction of a line, start to end; None for other kinds.
    center, normal, radius : an arc's or circle's centre (3,), unit axis (3,) and radius (the
        arc runs counter-clockwise about ``normal``); None for lines and polylines.
    sweep : an arc's angle in radians (2 pi for a circle); None for lines and polylines.
    """

    points: np.ndarray
    closed: bool
    kind: str
    indices: np.ndarray
    corners: tuple[int, int] = (-1, -1)
    direction: np.ndarray | None = None
    center: np.ndarray | None = None
    normal: np.ndarray | None = None
    radius: float | None = None
    sweep: float | None = None

    @property
    def length(self) -> float:
        """Length of the polyline through ``points`` (closing segment included when closed)."""
        p = self.points
        if len(p) < 2:
            return 0.0
        if self.closed:
            p = np.vstack([p, p[:1]])
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    def to_json(self) -> dict:
        """A JSON-ready dict: kind, closed, points, length, corners, indices and the fit."""
        out = {
            "kind": self.kind,
            "closed": self.closed,
            "points": np.round(self.points, 9).tolist(),
            "length": round(self.length, 9),
            "corners": [int(c) for c in self.corners],
        }
        for name in ("direction", "center", "normal"):
            value = getattr(self, name)
            if value is not None:
                out[name] = np.round(value, 9).tolist()
        if self.radius is not None:
            out["radius"] = round(float(self.radius), 9)
            out["sweep_deg"] = round(float(np.degrees(self.sweep)), 6)
        out["indices"] = self.indices.tolist()
        return out


@dataclass
class Curves:
    """What ``trace_curves`` answers.

    curves : the traced curves, longest first.
    corners : (c, 3) float64 points where three or more curves meet or a curve turns sharply.
    spacing : the spacing unit h the trace worked in.
    seconds : time the trace took.
    counts : curves per kind.
    """

    curves: list[Curve]
    corners: np.ndarray
    spacing: float
    seconds: float = 0.0
    counts: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.curves)

    def __iter__(self):
        return iter(self.curves)

    def to_json(self) -> dict:
        """``{"curves": [...], "corners": [[x, y, z], ...], "spacing": h}``."""
        return {
            "curves": [c.to_json() for c in self.curves],
            "corners": np.round(self.corners, 9).tolist(),
            "spacing": self.spacing,
        }


def trace_curves(
    points: np.ndarray,
    detection: Detection,
    *,
    spacing: float | None = None,
    corner_angle: float = 40.0,
    gap: float = 10.0,
    min_length: float = 2.0,
    tolerance: float = 0.3,
) -> Curves:
    """Trace the sharp points of a detection into curves, split at corners and fitted.

    Only the sharp points are read, so the cost follows their number, not the cloud's. A
    tiled detection answers for the whole cloud in input order: one trace over all its sharp
    points gives curves that cross tile borders whole, with nothing to stitch.

    Parameters
    ----------
    points : (n, 3) float
        The cloud the detection answers for, in input order (``detection.points``).
    detection : Detection
        Its ``labels`` pick the sharp points, ``sharpness`` weighs them (and, from SUPPORT of
        the ``threshold`` up, leads free curve ends on), ``normals`` locate the edge between
        two faces. Whole clouds and tiled ones alike (see the module docstring).
    spacing : float, optional
        The spacing unit h; default ``detection.spacing``, else a quick estimate from a sample.
    corner_angle : float
        Degrees: a chain splits where its direction turns by more than this, and two chain ends
        continue one another when their directions differ by less.
    gap : float
        Chain ends facing each other up to this many h apart are joined across the gap (one
        beyond SHORT_GAP h only where each lies within GAP_SIDE h of the other's way ahead).
    min_length : float
        Curves shorter than this many h, meeting no corner, are left out (stray detections).
    tolerance : float
        RMS deviation, in h, up to which a curve is fitted as a line or an arc (its largest
        deviation may be four times this).

    Returns
    -------
    Curves
        The curves (points (m, 3), closed, kind, fit, the input indices each explains) and the
        corners (c, 3).
    """
    start = time.perf_counter()
    points = as_points(points)
    if not isinstance(detection, Detection):
        raise InputError("detection must be the Detection that detect returned", "bad_input")
    if len(points) != detection.n_points:
        raise InputError(
            f"points ({len(points)}) and detection ({detection.n_points}) differ in length",
            "bad_shape",
        )
    for name, value, low, high in (
        ("corner_angle", corner_angle, 0.0, 180.0),
        ("gap", gap, 0.0, np.inf),
        ("min_length", min_length, 0.0, np.inf),
        ("tolerance", tolerance, 0.0, np.inf),
    ):
        if not (np.isfinite(value) or high == np.inf) or not low < value < high:
            raise InputError(f"{name} must lie in ({low:g}, {high:g}), got {value!r}", "bad_input")
    h = spacing if spacing is not None else detection.spacing
    if h is None or not h > 0:
        from mslcore.features import rough_spacing

        h = rough_spacing(points) if spacing is None else h
    if not (np.isfinite(h) and h > 0):
        raise InputError(f"spacing must be a positive finite number, got {spacing!r}", "bad_input")
    h = float(h)
    sharp = np.flatnonzero(np.asarray(detection.labels, dtype=bool))
    sharpness = np.asarray(detection.sharpness, dtype=np.float64)
    tracer = _Tracer(
        points[sharp],
        sharpness[sharp],
        np.asarray(detection.normals, dtype=np.float64)[sharp],
        h,
        cos_corner=float(np.cos(np.radians(corner_angle))),
        gap=gap,
        tolerance=tolerance,
        support=points[sharpness >= SUPPORT * detection.threshold],
    )
    curves, corners = tracer.run(sharp)
    curves = [c for c in curves if c.closed or c.length >= min_length * h or max(c.corners) >= 0]
    curves.sort(key=lambda c: -c.length)
    counts = {kind: sum(c.kind == kind for c in curves) for kind in KINDS}
    return Curves(curves, corners, h, time.perf_counter() - start, counts)


class _Tracer:
    """The steps of ``trace_curves`` on the sharp points P (m, 3) with weights and normals."""

    def __init__(self, P, weight, normals, h, *, cos_corner, gap, tolerance, support):
        self.P, self.weight, self.normals, self.h = P, weight, normals, h
        self.support = support
        self.cos_corner, self.gap, self.tolerance = cos_corner, gap, tolerance

    def run(self, sharp: np.ndarray) -> tuple[list[Curve], np.ndarray]:
        if len(self.P) < 3:
            return [], np.zeros((0, 3))
        X = self.contract()
        nodes, owner = self.nodes(X)
        if len(nodes) < 2:
            return [], np.zeros((0, 3))
        loops, taken = self.small_loops(nodes, owner)
        tangent, linear = self.tangents(nodes)
        linear &= ~taken
        links = self.links(nodes, tangent, linear)
        order, starts, closed = _walk_chains(links)
        # chains of one or two nodes are duplicates beside a chain or scraps where curves
        # meet: their nodes count with the tangent-less ones
        lengths = np.diff(starts)
        loose = ~linear
        loose[order[np.repeat(lengths < MIN_CHAIN, lengths)]] = True
        loose &= ~taken
        chains = []
        for t in np.flatnonzero(lengths >= MIN_CHAIN):
            chains += self.split_turns(nodes, order[starts[t] : starts[t + 1]], bool(closed[t]))
        curves, corners = self.assemble(nodes, chains, loose)
        curves += [(loop, True, (-1, -1)) for loop in loops]
        # each sharp point goes with its node's curve (a node where a curve turns into the
        # next ends both: it goes with the first)
        curve_of = np.full(len(nodes), -1, dtype=np.int64)
        for i, (node_ids, _, _) in enumerate(curves):
            free = node_ids[curve_of[node_ids] < 0]
            curve_of[free] = i
        point_curve = curve_of[owner]
        by_curve = np.argsort(point_curve, kind="stable")
        bounds = np.searchsorted(point_curve[by_curve], np.arange(len(curves) + 1))
        indices = [np.sort(sharp[by_curve[bounds[i] : bounds[i + 1]]]) for i in range(len(curves))]
        corners = np.asarray(corners, dtype=np.float64).reshape(-1, 3)
        out = [self.fit_curve(nodes, curve, corners, idx) for curve, idx in zip(curves, indices)]
        moved = self.refine_corners(out, corners)
        for i, curve in enumerate(curves):
            if np.isin(curve[2], moved).any():
                out[i] = self.fit_curve(nodes, curve, corners, indices[i])
        curves, out, corners, indices = self.merge_smooth(nodes, curves, out, corners, indices)
        return self.extend_free_ends(nodes, curves, out, corners, indices), corners

    # ---------------------------------------------------------------- 1. centre line

    def contract(self) -> np.ndarray:
        """(m, 3) the sharp points moved onto the band's centre line, then onto the edge; in
        chunks of CHUNK points, so memory stays flat however many sharp points there are."""
        P, h = self.P, self.h
        m, k = len(P), min(EDGE_K, len(P))
        dist, nbr = cKDTree(P).query(P, k=k, distance_upper_bound=EDGE_RADIUS * h, workers=-1)
        dist, nbr = dist.reshape(m, k), nbr.reshape(m, k)
        valid = nbr < m
        nbr = np.where(valid, nbr, np.arange(m)[:, None])
        X, moved = P.copy(), np.empty_like(P)
        for _ in range(CONTRACTION_ROUNDS):
            _contract_round(X, nbr, dist, self.weight, CONTRACTION_RADIUS * h, moved)
            X, moved = moved, X
        for rows in _chunks(m):
            X[rows] = self.onto_edge(X[rows], nbr[rows], valid[rows], rows)
        return X

    def onto_edge(self, X, nbr, valid, rows) -> np.ndarray:
        """Move contracted points ``X`` (the sharp points ``rows``, their neighbours ``nbr``)
        onto the line where the two planes of their neighbourhood's faces meet, where the
        normals split into two faces at an angle that locates the line."""
        P, h = self.P, self.h
        N = self.normals[nbr]  # (c, k, 3) unoriented
        # two-means of the unoriented normals, from the point's own normal and the neighbour's
        # normal least like it
        first = self.normals[rows]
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

    # ---------------------------------------------------------------- 2. nodes

    def nodes(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Nodes about NODE_SPACING h apart (the mean of the contracted points each explains),
        and every sharp point's node."""
        from mslcore.simplify import simplify

        kept = simplify(X, target_points=None, spacing=NODE_SPACING * self.h)
        owner = kept.representative
        count = np.bincount(owner, minlength=len(kept.indices)).astype(np.float64)
        nodes = np.stack(
            [np.bincount(owner, X[:, d], minlength=len(count)) for d in range(3)], axis=1
        )
        return nodes / count[:, None], owner

    def small_loops(self, nodes, owner) -> tuple[list[np.ndarray], np.ndarray]:
        """Rings of nodes too tight to chain (a hole a few h across): each group of nodes,
        linked up to LOOP_LINK h, at most LOOP_SIZE h across and at least LOOP_NODES strong,
        that a circle fits. Their nodes move onto the circle through the sharp points they
        explain (the contraction pulls a tight ring's nodes inwards). Returns the rings'
        node ids in order around them, and (q,) bool: the nodes they take."""
        h, tol = self.h, LOOP_TOLERANCE * self.h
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
            fitted = circle(self.P[np.isin(owner, ids)])
            if fitted is not None:
                c, normal, radius = fitted
                D = nodes[ids] - c
                D -= np.outer(D @ normal, normal)
                nodes[ids] = c + radius * D / np.maximum(np.linalg.norm(D, axis=1), 1e-300)[:, None]
            loops.append(ids)
            taken[ids] = True
        return loops, taken

    # ---------------------------------------------------------------- 3. chains

    def tangents(self, nodes) -> tuple[np.ndarray, np.ndarray]:
        """(q, 3) unit tangents and (q,) bool: the node's neighbourhood is a line.

        The neighbourhood is read at two scales: TANGENT_K nodes within TANGENT_RADIUS, and
        the nearest SMALL_K of them within SMALL_RADIUS, which still look like a line where
        the wider one bends (a hole a few h across) or takes in a parallel edge close by."""
        k = min(TANGENT_K, len(nodes))
        dist, nbr = cKDTree(nodes).query(nodes, k=k, distance_upper_bound=TANGENT_RADIUS * self.h)
        dist, nbr = dist.reshape(len(nodes), k), nbr.reshape(len(nodes), k)
        valid = nbr < len(nodes)
        nbr = np.where(valid, nbr, np.arange(len(nodes))[:, None])
        Y = nodes[nbr]
        tangent, linear = None, None
        for w in (valid, valid & (np.arange(k) < SMALL_K) & (dist <= SMALL_RADIUS * self.h)):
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

    def links(self, nodes, tangent, linear) -> np.ndarray:
        """(q, 2) int64 the mutual ahead/behind neighbours of each linear node, -1 for none."""
        q = len(nodes)
        k = min(LINK_K + 1, q)
        dist, nbr = cKDTree(nodes).query(nodes, k=k, distance_upper_bound=LINK_RADIUS * self.h)
        dist, nbr = dist.reshape(q, k)[:, 1:], nbr.reshape(q, k)[:, 1:]
        valid = nbr < q
        nbr = np.where(valid, nbr, 0)
        step = nodes[nbr] - nodes[:, None, :]
        along = np.einsum("qkd,qd->qk", step, tangent) / np.maximum(dist, 1e-300)
        aligned = np.abs(np.einsum("qkd,qd->qk", tangent[nbr], tangent)) >= self.cos_corner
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

    def split_turns(self, nodes, chain, closed) -> list[tuple[np.ndarray, bool]]:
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
        turning = inner & (cos < self.cos_corner)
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

    # ---------------------------------------------------------------- 4. corners and gaps

    def assemble(self, nodes, chains, loose):
        """Join chain ends that continue one another, place corners where ends meet otherwise.

        Returns ([(node ids, closed, (corner at start, corner at end))], corners list)."""
        h = self.h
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
            if len(ends) == 2 and end_dir[ends[0]] @ end_dir[ends[1]] <= -self.cos_corner:
                if ends[0] // 2 != ends[1] // 2 or len(chains[open_ids[ends[0] // 2]][0]) > 3:
                    partner[ends[0]], partner[ends[1]] = ends[1], ends[0]
            elif len(ends) >= 2:
                corner_of[ends] = len(corners)
                corners.append(meeting_point(end_pos[ends], end_dir[ends], h))
        meet_ahead(end_pos, end_dir, partner, corner_of, corners, h, self.cos_corner)
        snap_to_corners(end_pos, end_dir, partner, corner_of, corners, h)
        join_gaps(end_pos, end_dir, partner, corner_of, h, self.gap)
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

    # ---------------------------------------------------------------- 5. fits

    def fit(self, polyline, core, closed, indices, ends) -> Curve:
        """A line, arc or circle fitted to the curve's nodes ``polyline[core]`` (the corners
        it ends at only place its ends), else the smoothed polyline (``fit_piece``)."""
        f = fit_piece(polyline, core, closed, self.h, self.tolerance)
        corners = (int(ends[0]), int(ends[1]))
        return Curve(f.points, closed, f.kind, indices, corners, *f[2:])

    def fit_curve(self, nodes, curve, corners, indices, tips=(None, None)) -> Curve:
        """Fit one assembled curve (node ids, closed, corners at its ends): its nodes, led
        into the corners it ends at (or, at a free end, to the point ``tips`` gives)."""
        node_ids, is_closed, ends = curve
        polyline, core = nodes[node_ids], slice(0, len(node_ids))
        if not is_closed:
            head = [corners[ends[0]]] if ends[0] >= 0 else [] if tips[0] is None else [tips[0]]
            tail = [corners[ends[1]]] if ends[1] >= 0 else [] if tips[1] is None else [tips[1]]
            polyline = np.vstack([*head, polyline, *tail])
            core = slice(len(head), len(head) + len(node_ids))
        return self.fit(polyline, core, is_closed, indices, ends)

    def merge_smooth(self, nodes, curves, fitted, corners, indices):
        """Join the two curves of a corner only they end at where, fitted, they turn by less
        than the corner angle (the corner was a chain's wobble, not the part's); a curve
        whose two ends meet so is closed. Answers the curves (assembled and fitted), the
        corners left and the input indices of each curve."""
        attached: dict[int, list[tuple[int, int]]] = {}
        for i, c in enumerate(fitted):
            if not c.closed:
                for side in (0, 1):
                    if c.corners[side] >= 0:
                        attached.setdefault(c.corners[side], []).append((i, side))
        smooth = []
        for k, at in attached.items():
            if len(at) == 2:
                a, b = (
                    tangent_out(fitted[i].points, fitted[i].kind, side, self.h) for i, side in at
                )
                if -(a @ b) >= self.cos_corner:
                    smooth.append(k)
        if not smooth:
            return curves, fitted, corners, indices
        curves = [(ids, closed, tuple(ends)) for ids, closed, ends in curves]
        indices, fitted = list(indices), list(fitted)
        alive = [True] * len(curves)
        for k in smooth:
            at = [
                (i, side)
                for i, (_, closed, ends) in enumerate(curves)
                if alive[i] and not closed
                for side in (0, 1)
                if ends[side] == k
            ]
            if len(at) != 2:
                continue
            (i, si), (j, sj) = at
            ids_i, _, ends_i = curves[i]
            if i == j:
                curves[i] = (ids_i if ids_i[0] != ids_i[-1] else ids_i[:-1], True, (-1, -1))
            else:
                ids_j, _, ends_j = curves[j]
                if si == 0:
                    ids_i, ends_i = ids_i[::-1], ends_i[::-1]
                if sj == 1:
                    ids_j, ends_j = ids_j[::-1], ends_j[::-1]
                ids = np.concatenate([ids_i, ids_j[1:] if ids_j[0] == ids_i[-1] else ids_j])
                curves[i] = (ids, False, (ends_i[0], ends_j[1]))
                indices[i] = np.sort(np.concatenate([indices[i], indices[j]]))
                alive[j] = False
            fitted[i] = None
        # drop the corners joined through, renumber the rest
        used = np.zeros(len(corners), dtype=bool)
        for i, (_, closed, ends) in enumerate(curves):
            if alive[i] and not closed:
                used[[e for e in ends if e >= 0]] = True
        renumber = np.cumsum(used) - 1
        corners = corners[used]
        out, kept, kept_indices = [], [], []
        for i, (ids, closed, ends) in enumerate(curves):
            if not alive[i]:
                continue
            ends = tuple(int(renumber[e]) if e >= 0 else -1 for e in ends)
            if fitted[i] is None:
                out.append(self.fit_curve(nodes, (ids, closed, ends), corners, indices[i]))
            else:
                fitted[i].corners = ends
                out.append(fitted[i])
            kept.append((ids, closed, ends))
            kept_indices.append(indices[i])
        return kept, out, corners, kept_indices

    def extend_free_ends(self, nodes, curves, fitted, corners, indices) -> list[Curve]:
        """Lead each free curve end on along its way ahead as far as the cloud's points of
        some sharpness (``support``: below the detection threshold too) go on, every
        SUPPORT_STEP h within SUPPORT_RADIUS h, up to EXTEND h: the last h or two of an edge
        before a corner or a gap are often detected too weakly to chain."""
        if not len(self.support):
            return fitted
        h = self.h
        tree = cKDTree(self.support)
        steps = np.arange(1, int(EXTEND / SUPPORT_STEP) + 1) * SUPPORT_STEP * h
        for i, c in enumerate(fitted):
            if c.closed or len(c.points) < 2 or min(c.corners) >= 0:
                continue
            tips, longer = [None, None], False
            for side in (0, 1):
                if c.corners[side] >= 0:
                    continue
                q = c.points[0 if side == 0 else -1]
                ahead = -tangent_out(c.points, c.kind, side, h)
                near = tree.query_ball_point(
                    q + steps[:, None] * ahead, SUPPORT_RADIUS * h, return_length=True
                )
                run = int(np.argmin(np.append(near > 0, False)))
                if run >= 2:
                    tips[side], longer = q + steps[run - 1] * ahead, True
            if longer:
                fitted[i] = self.fit_curve(nodes, curves[i], corners, indices[i], tuple(tips))
        return fitted

    def refine_corners(self, curves, corners) -> np.ndarray:
        """Move each corner where two or more fitted lines end onto the point nearest to those
        lines, where that is at most REFINE h from it (the lines' directions, fitted over
        whole curves, locate a corner better than the chain ends that placed it). Answers
        the corners moved."""
        lines: dict[int, list[Curve]] = {}
        for c in curves:
            if c.kind == "line":
                for k in set(c.corners) - {-1}:
                    lines.setdefault(k, []).append(c)
        moved = []
        for k, at in lines.items():
            if len(at) < 2:
                continue
            x = nearest_to_lines(
                np.stack([c.points[0] for c in at]), np.stack([c.direction for c in at])
            )
            if x is not None and np.linalg.norm(x - corners[k]) <= REFINE * self.h:
                corners[k] = x
                moved.append(k)
        return np.asarray(moved, dtype=np.int64)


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
    for i in prange(m):
        sw = cx = cy = cz = 0.0
        for t in range(k):
            d = dist[i, t]
            if not d <= radius:
                continue
            j = nbr[i, t]
            w = weight[j] * np.exp(-((d / radius) ** 2))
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
            d = dist[i, t]
            if not d <= radius:
                continue
            j = nbr[i, t]
            w = weight[j] * np.exp(-((d / radius) ** 2))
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
def _walk_chains(links):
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
