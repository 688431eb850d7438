"""Sharp points to curves: the feature network as lines, circular arcs, circles and polylines.

``trace_curves`` works on the sharp points of a ``Detection`` only (a few per cent of a cloud),
in the spacing unit h, with array operations throughout (loops run over curves, never points):

1. **Centre line.** The sharp band, about 2 h wide, is contracted onto its centre line: each
   sharp point moves onto the principal line of its sharpness-weighted neighbourhood (a few
   rounds, fixed neighbours), then, where its neighbourhood's normals fall into two faces, onto
   the intersection of the two planes fitted to them (the edge itself: the band's centroid of a
   convex edge lies inside the solid).
2. **Nodes.** The contracted points are thinned to nodes about h apart (Poisson disk); every
   sharp point is explained by its nearest node.
3. **Chains.** Each node with a clear tangent links to its nearest node ahead and behind
   (within a cone of its tangent); mutual links form chains (open or closed). Nodes without a
   clear tangent are where curves meet.
4. **Corners and gaps.** Chains are split where the direction turns sharply; chain ends that
   gather (with the tangent-less nodes between them) are joined when two continue one another,
   and meet at a corner otherwise (three or more ends, or a turn); ends facing each other across
   a small gap are joined.
5. **Fits.** Each curve is fitted as a line, else a circular arc (a circle when closed), else
   kept as a smoothed polyline.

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
T_MARGIN = 3  # nodes from a curve's ends within which no other curve ends at it
REFINE = 3.0  # h: how far the lines ending at a corner may move it
TANGENT_REACH = 3.0  # h along a fitted curve over which the way it leaves a corner is read
SUPPORT = 0.5  # of the detection threshold: the sharpness of the points a free end is led on by
SUPPORT_STEP = 0.5  # h
SUPPORT_RADIUS = 1.0  # h
EXTEND = 6.0  # h: how far a free end is led on, at most
CLUSTER_RADIUS = 2.5  # h: chain ends and tangent-less nodes this close gather into one meeting
REACH = 4.0  # h: how far ahead of a chain end its corner may lie
MEET_SIDE = 1.0  # h: how far beside a chain end's way ahead its corner may lie
GAP_SIDE = 2.5  # h: how far beside a chain end's way ahead the end across a long gap may lie
SHORT_GAP = 4.0  # h: up to which a gap is bridged in GAP_CONE alone
GAP_CONE = 0.9  # cos of the angle up to which ends across a gap face each other
END_NODES = 6  # nodes whose line gives the direction out of a chain end
MIN_CHAIN = 3  # nodes of a chain, at least
TURN_SPAN = 2  # nodes either side over which a chain's turning angle is measured
ARC_STEP_DEG = 5.0  # sampling of fitted arcs and circles, at most this many degrees a step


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
        Its ``labels`` pick the sharp points, ``sharpness`` weighs them, ``normals`` locate the
        edge between two faces. Whole clouds and tiled ones alike (see the module docstring).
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
                a, b = (_tangent_out(fitted[i], side, self.h) for i, side in at)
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
        keep = used
        renumber = np.cumsum(keep) - 1
        corners = corners[keep]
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
            if c.closed or len(c.points) < 2 or max(c.corners) >= 0 and min(c.corners) >= 0:
                continue
            tips, longer = [None, None], False
            for side in (0, 1):
                if c.corners[side] >= 0:
                    continue
                q = c.points[0 if side == 0 else -1]
                ahead = -_tangent_out(c, side, h)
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
            pos = np.stack([c.points[0] for c in at])
            direction = np.stack([c.direction for c in at])
            projector = np.eye(3)[None] - direction[:, :, None] * direction[:, None, :]
            A, b = projector.sum(axis=0), np.einsum("eij,ej->i", projector, pos)
            if np.linalg.cond(A) > 1e3:
                continue
            x = np.linalg.solve(A, b)
            if np.linalg.norm(x - corners[k]) <= REFINE * self.h:
                corners[k] = x
                moved.append(k)
        return np.asarray(moved, dtype=np.int64)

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
        group = _components(len(nodes), pairs)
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
            if _fit_arc(nodes[ids], slice(0, len(ids)), centre, vt, True, tol, h) is None:
                continue
            circle = _circle(self.P[np.isin(owner, ids)])
            if circle is not None:
                c, normal, radius = circle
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
                end_dir.append(_end_direction(nodes[tail]))
        end_pos, end_dir = np.asarray(end_pos), np.asarray(end_dir)
        n_ends = len(end_pos)
        # meetings: ends and tangent-less nodes within CLUSTER_RADIUS of one another
        loose = np.flatnonzero(loose)
        members = np.vstack([end_pos, nodes[loose]])
        pairs = cKDTree(members).query_pairs(CLUSTER_RADIUS * h, output_type="ndarray")
        group = _components(len(members), pairs)[:n_ends]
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
                corners.append(_meeting_point(end_pos[ends], end_dir[ends], h))
        self.meet_ahead(end_pos, end_dir, partner, corner_of, corners)
        self.snap_to_corners(end_pos, end_dir, partner, corner_of, corners)
        self.join_gaps(end_pos, end_dir, partner, corner_of)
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
        return self.meet_curves(nodes, curves, corners), corners

    def meet_curves(self, nodes, curves, corners) -> list:
        """T-junctions: a free curve end whose way ahead, up to REACH h, passes within
        MEET_SIDE h of another curve's node (one at least T_MARGIN nodes from that curve's
        ends) ends at a new corner there, where that curve is split in two."""
        h = self.h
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
            tip, direction = nodes[tail[-1]], _end_direction(nodes[tail])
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
                    _meeting_point(np.stack([tip, nodes[node]]), np.stack([direction, course]), h)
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

    def meet_ahead(self, end_pos, end_dir, partner, corner_of, corners) -> None:
        """Place a corner where the ways ahead of free ends (no partner, no corner) meet: two
        or more ends whose rays, up to REACH h long, pass within MEET_SIDE h of one another
        and turn into each other (a corner whose last h or two were not detected)."""
        h = self.h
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
        meet = (gap <= MEET_SIDE * h) & (b > -self.cos_corner) & (i // 2 != j // 2)
        if not meet.any():
            return
        group = _components(len(end_pos), np.stack([i[meet], j[meet]], axis=1))
        for g in np.unique(group[np.concatenate([i[meet], j[meet]])]):
            ends = np.flatnonzero(group == g)
            corner_of[ends] = len(corners)
            corners.append(_meeting_point(end_pos[ends], end_dir[ends], h))

    def snap_to_corners(self, end_pos, end_dir, partner, corner_of, corners) -> None:
        """Free ends with a corner ahead, up to REACH h away and within MEET_SIDE h of their
        way ahead, end at that corner (the nearest such)."""
        h = self.h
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
                if (
                    along >= -MEET_SIDE * h
                    and np.linalg.norm(v - along * end_dir[e]) <= MEET_SIDE * h
                ):
                    corner_of[e] = c
                    break

    def join_gaps(self, end_pos, end_dir, partner, corner_of) -> None:
        """Pair free ends (no partner, no corner) that face each other up to ``gap`` h apart,
        nearest first: each end's way ahead points at the other (within GAP_CONE) and, across
        a gap longer than SHORT_GAP h, passes within GAP_SIDE h of it: a long gap is bridged
        only along a straight course."""
        h = self.h
        free = np.flatnonzero((partner < 0) & (corner_of < 0))
        if len(free) < 2:
            return
        pairs = cKDTree(end_pos[free]).query_pairs(self.gap * h, output_type="ndarray")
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

    # ---------------------------------------------------------------- 5. fits

    def fit(self, polyline, core, closed, indices, ends) -> Curve:
        """A line, arc or circle fitted to the curve's nodes ``polyline[core]`` (the corners
        it ends at only place its ends), else the smoothed polyline."""
        h, tol = self.h, self.tolerance * self.h
        corners = (int(ends[0]), int(ends[1]))
        nodes = polyline[core]
        if len(nodes) < 2:
            return Curve(polyline, closed, "polyline", indices, corners)
        centre = nodes.mean(axis=0)
        vt = np.linalg.svd(nodes - centre, full_matrices=False)[2]
        if len(vt) < 3:
            vt = np.vstack([vt, np.zeros((3 - len(vt), 3))])
        if not closed:
            direction = vt[0]
            D = nodes - centre
            if _fits(np.linalg.norm(D - np.outer(D @ direction, direction), axis=1), tol):
                t = (polyline[[0, -1]] - centre) @ direction
                if t[1] < t[0]:
                    direction = -direction
                    t = -t
                ends_xyz = centre + np.outer(t, direction)
                return Curve(ends_xyz, False, "line", indices, corners, direction=direction)
        if len(nodes) >= 5:
            arc = _fit_arc(polyline, core, centre, vt, closed, tol, h)
            if arc is not None:
                pts, c, normal, radius, sweep, kind = arc
                return Curve(pts, closed, kind, indices, corners, None, c, normal, radius, sweep)
        return Curve(_smooth(polyline, closed), closed, "polyline", indices, corners)


def _end_direction(tail: np.ndarray) -> np.ndarray:
    """Unit direction out of a chain through its last nodes ``tail`` (ending at the tip):
    their principal line, pointing from the first to the tip."""
    centred = tail - tail.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0]
    return axis if (tail[-1] - tail[0]) @ axis >= 0 else -axis


def _tangent_out(curve: Curve, side: int, h: float) -> np.ndarray:
    """Unit direction in which a fitted curve leaves its end ``side`` (0: start, 1: end):
    a line's direction, else the chord to the point TANGENT_REACH h along it."""
    P = curve.points if side == 0 else curve.points[::-1]
    if curve.kind == "line" or len(P) < 3:
        d = P[-1] - P[0]
    else:
        run = np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))
        d = P[min(int(np.searchsorted(run, TANGENT_REACH * h)) + 1, len(P) - 1)] - P[0]
    return d / max(float(np.linalg.norm(d)), 1e-300)


def _circle(points: np.ndarray):
    """(centre, unit normal, radius) of the circle fitted to points around it (their plane,
    then an algebraic fit in it), or None where they do not pin one down."""
    if len(points) < 5:
        return None
    centre = points.mean(axis=0)
    u, v, normal = np.linalg.svd(points - centre, full_matrices=False)[2]
    D = points - centre
    x, y = D @ u, D @ v
    A = np.stack([x, y, np.ones_like(x)], axis=1)
    sol = np.linalg.lstsq(A, x * x + y * y, rcond=None)[0]
    cx, cy = sol[0] / 2, sol[1] / 2
    r2 = sol[2] + cx * cx + cy * cy
    if not r2 > 0:
        return None
    return centre + cx * u + cy * v, normal, float(np.sqrt(r2))


def _fits(dist: np.ndarray, tol: float) -> bool:
    return bool(np.sqrt(np.mean(dist**2)) <= tol and dist.max() <= 4.0 * tol)


def _fit_arc(polyline, core, centre, vt, closed, tol, h):
    """An arc (circle when closed) fitted to ``polyline[core]`` and running from the first to
    the last point of ``polyline``, or None where none fits."""
    normal, u, v = vt[2], vt[0], vt[1]
    D = polyline - centre
    if not _fits(np.abs(D[core] @ normal), tol):
        return None
    x, y = D @ u, D @ v
    xc, yc = x[core], y[core]
    A = np.stack([xc, yc, np.ones_like(xc)], axis=1)
    sol = np.linalg.lstsq(A, xc * xc + yc * yc, rcond=None)[0]
    cx, cy = sol[0] / 2, sol[1] / 2
    r2 = sol[2] + cx * cx + cy * cy
    if not r2 > 0:
        return None
    radius = float(np.sqrt(r2))
    extent = float(np.ptp(polyline, axis=0).max())
    if radius > 50.0 * max(extent, h):
        return None
    if not _fits(np.abs(np.hypot(xc - cx, yc - cy) - radius), tol):
        return None
    angle = np.unwrap(np.arctan2(y - cy, x - cx))
    steps = np.diff(angle)
    if len(steps) and not ((steps >= -1e-9).all() or (steps <= 1e-9).all()):
        forward = np.mean(steps > 0)
        if min(forward, 1 - forward) > 0.1:  # back and forth: not an arc
            return None
    c3 = centre + cx * u + cy * v
    if angle[-1] < angle[0]:  # counter-clockwise about the normal
        normal, v, angle = -normal, -v, -angle
    if closed:
        sweep, kind, a0 = 2 * np.pi, "circle", float(angle[0])
        if abs(angle[-1] - angle[0]) < 1.5 * np.pi:
            return None
    else:
        sweep, kind, a0 = float(angle[-1] - angle[0]), "arc", float(angle[0])
        if sweep < np.radians(10.0):
            return None
    step = min(np.radians(ARC_STEP_DEG), h / radius)
    count = max(int(np.ceil(sweep / step)), 2)
    t = a0 + np.linspace(0.0, sweep, count + (0 if closed else 1), endpoint=not closed)
    pts = c3 + radius * (np.outer(np.cos(t), u) + np.outer(np.sin(t), v))
    return pts, c3, normal, radius, float(sweep), kind


def _smooth(polyline: np.ndarray, closed: bool) -> np.ndarray:
    """One pass of a [1, 2, 1] / 4 filter; open ends stay where they are."""
    if len(polyline) < 3:
        return polyline
    if closed:
        return (np.roll(polyline, 1, axis=0) + 2 * polyline + np.roll(polyline, -1, axis=0)) / 4
    out = polyline.copy()
    out[1:-1] = (polyline[:-2] + 2 * polyline[1:-1] + polyline[2:]) / 4
    return out


def _meeting_point(pos: np.ndarray, direction: np.ndarray, h: float) -> np.ndarray:
    """The point nearest to the lines through the ends along their directions, or the ends'
    mean where those lines do not pin one down near the ends."""
    mean = pos.mean(axis=0)
    projector = np.eye(3)[None] - direction[:, :, None] * direction[:, None, :]
    A, b = projector.sum(axis=0), np.einsum("eij,ej->i", projector, pos)
    if np.linalg.cond(A) > 1e3:
        return mean
    x = np.linalg.solve(A, b)
    return x if np.linalg.norm(x - mean) <= 3.0 * h else mean


def _chunks(n: int):
    """Slices of at most CHUNK rows covering range(n)."""
    return (slice(start, min(n, start + CHUNK)) for start in range(0, n, CHUNK))


def _components(n: int, pairs: np.ndarray) -> np.ndarray:
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph.tocsr(), directed=False)[1]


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
