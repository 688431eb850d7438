"""Fits of traced curves: lines, circular arcs and circles, else a smoothed polyline (step 5).

``trace_curves`` (``mslcore.curves``) assembles each curve as ordered nodes on the sharp band's
centre line, led into the corners it ends at; ``fit_curve`` fits it (``fit_piece``). A line or
an arc is kept where the nodes lie within the tolerance of it (RMS, and four times that at
most); the corners only place the ends. Once fitted, corners where lines end move onto the
point nearest to those lines (``refine_corners``), free ends whose fitted ways ahead face
each other across a gap are paired (``bridge_free_ends``), two curves meeting alone at a corner
(or such a pair) where they turn by less than the corner angle are joined (``merge_smooth``),
and a free end is led on along its way ahead as far as points of some sharpness go on
(``extend_free_ends``). Lengths are in the cloud's units, tolerances in units of the spacing h.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from mslcore.curve_result import Curve

__all__ = [
    "Fit",
    "bridge_free_ends",
    "circle",
    "extend_free_ends",
    "fit_arc",
    "fit_curve",
    "fit_piece",
    "merge_smooth",
    "nearest_to_lines",
    "refine_corners",
    "tangent_out",
]

ARC_STEP_DEG = 5.0  # sampling of fitted arcs and circles, at most this many degrees a step
TANGENT_REACH = 3.0  # h along a fitted curve over which the way it leaves an end is read
REFINE = 3.0  # h: how far the lines ending at a corner may move it
SUPPORT_STEP = 0.5  # h
SUPPORT_RADIUS = 1.0  # h
EXTEND = 6.0  # h: how far a free end is led on, at most


class Fit(NamedTuple):
    """A fitted curve: its vertices and kind, and the fit's parameters where it has them
    (``direction`` for a line; ``center``, ``normal``, ``radius``, ``sweep`` for an arc or
    circle; see ``mslcore.curves.Curve``)."""

    points: np.ndarray
    kind: str
    direction: np.ndarray | None = None
    center: np.ndarray | None = None
    normal: np.ndarray | None = None
    radius: float | None = None
    sweep: float | None = None


def fit_piece(polyline: np.ndarray, core: slice, closed: bool, h: float, tolerance: float) -> Fit:
    """A line, arc or circle fitted to a curve's nodes ``polyline[core]`` (the points before and
    after the core, the corners it ends at, only place its ends), else the smoothed polyline.

    Parameters
    ----------
    polyline : (m, 3) the curve's points in order.
    core : the slice of ``polyline`` that the fit must follow.
    closed : whether the curve is a loop (a circle, never a line).
    h : the spacing unit.
    tolerance : RMS deviation, in h, up to which a line or an arc fits.
    """
    tol = tolerance * h
    nodes = polyline[core]
    if len(nodes) < 2:
        return Fit(polyline, "polyline")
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
            return Fit(centre + np.outer(t, direction), "line", direction=direction)
    if len(nodes) >= 5:
        arc = fit_arc(polyline, core, centre, vt, closed, tol, h)
        if arc is not None:
            return arc
    return Fit(_smooth(polyline, closed), "polyline")


def fit_arc(polyline, core, centre, vt, closed, tol, h) -> Fit | None:
    """An arc (circle when closed) fitted to ``polyline[core]`` in the plane of ``vt`` (its
    principal axes about ``centre``), running from the first to the last point of ``polyline``;
    None where none fits within ``tol``."""
    normal, u, v = vt[2], vt[0], vt[1]
    D = polyline - centre
    if not _fits(np.abs(D[core] @ normal), tol):
        return None
    x, y = D @ u, D @ v
    xc, yc = x[core], y[core]
    fitted = _circle_in_plane(xc, yc)
    if fitted is None:
        return None
    cx, cy, radius = fitted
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
    return Fit(pts, kind, None, c3, normal, radius, float(sweep))


def circle(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(centre, unit normal, radius) of the circle fitted to points spread around it (their
    plane, then an algebraic fit in it), or None where they do not pin one down."""
    if len(points) < 5:
        return None
    centre = points.mean(axis=0)
    u, v, normal = np.linalg.svd(points - centre, full_matrices=False)[2]
    D = points - centre
    fitted = _circle_in_plane(D @ u, D @ v)
    if fitted is None:
        return None
    cx, cy, radius = fitted
    return centre + cx * u + cy * v, normal, radius


def tangent_out(points: np.ndarray, kind: str, side: int, h: float) -> np.ndarray:
    """Unit direction in which a fitted curve (its ``points`` and ``kind``) leaves its end
    ``side`` (0: start, 1: end): a line's direction, else the chord to the point
    TANGENT_REACH h along it."""
    P = points if side == 0 else points[::-1]
    if kind == "line" or len(P) < 3:
        d = P[-1] - P[0]
    else:
        run = np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))
        d = P[min(int(np.searchsorted(run, TANGENT_REACH * h)) + 1, len(P) - 1)] - P[0]
    return d / max(float(np.linalg.norm(d)), 1e-300)


def nearest_to_lines(pos: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
    """The point nearest (least squares) to the lines through ``pos`` (e, 3) along the unit
    ``direction`` (e, 3), or None where they are (nearly) parallel."""
    projector = np.eye(3)[None] - direction[:, :, None] * direction[:, None, :]
    A, b = projector.sum(axis=0), np.einsum("eij,ej->i", projector, pos)
    if np.linalg.cond(A) > 1e3:
        return None
    return np.linalg.solve(A, b)


def _fit(polyline, core, closed, indices, ends, h, tolerance) -> Curve:
    """A line, arc or circle fitted to the curve's nodes ``polyline[core]`` (the corners
    it ends at only place its ends), else the smoothed polyline (``fit_piece``)."""
    f = fit_piece(polyline, core, closed, h, tolerance)
    corners = (int(ends[0]), int(ends[1]))
    return Curve(f.points, closed, f.kind, indices, corners, *f[2:])


def fit_curve(nodes, curve, corners, indices, *, h, tolerance, tips=(None, None)) -> Curve:
    """Fit one assembled curve (node ids, closed, corners at its ends): its nodes, led
    into the corners it ends at (or, at a free end, to the point ``tips`` gives)."""
    node_ids, is_closed, ends = curve
    polyline, core = nodes[node_ids], slice(0, len(node_ids))
    if not is_closed:
        head = [corners[ends[0]]] if ends[0] >= 0 else [] if tips[0] is None else [tips[0]]
        tail = [corners[ends[1]]] if ends[1] >= 0 else [] if tips[1] is None else [tips[1]]
        polyline = np.vstack([*head, polyline, *tail])
        core = slice(len(head), len(head) + len(node_ids))
    return _fit(polyline, core, is_closed, indices, ends, h, tolerance)


def merge_smooth(nodes, curves, fitted, corners, indices, *, h, tolerance, cos_corner):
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
            a, b = (tangent_out(fitted[i].points, fitted[i].kind, side, h) for i, side in at)
            if -(a @ b) >= cos_corner:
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
            out.append(
                fit_curve(nodes, (ids, closed, ends), corners, indices[i], h=h, tolerance=tolerance)
            )
        else:
            fitted[i].corners = ends
            out.append(fitted[i])
        kept.append((ids, closed, ends))
        kept_indices.append(indices[i])
    return kept, out, corners, kept_indices


def bridge_free_ends(curves, fitted, corners, *, h, gap, cos_gap, cos_corner):
    """Pair free ends of fitted curves (no corner) that face each other across a gap of up
    to ``gap`` h, nearest first: each end's way ahead (the fitted line's or arc's tangent,
    steadier than the chain's last nodes that ``join_gaps`` read) points at the other within
    ``cos_gap`` (across a gap longer than SHORT_GAP h, within GAP_SIDE h of it, as in
    ``join_gaps``), and the two turn by less than the corner angle (``cos_corner``). Each pair
    gets a corner of its own, which ``merge_smooth`` then joins through. Answers the corners
    with those appended (``curves`` and ``fitted`` are updated in place)."""
    from mslcore.curve_ends import GAP_SIDE, SHORT_GAP  # curve_ends imports this module

    ends = [(i, side) for i, c in enumerate(fitted) if not c.closed for side in (0, 1)]
    ends = [(i, side) for i, side in ends if fitted[i].corners[side] < 0]
    if len(ends) < 2:
        return corners
    tip = np.stack([fitted[i].points[0 if side == 0 else -1] for i, side in ends])
    ahead = -np.stack([tangent_out(fitted[i].points, fitted[i].kind, side, h) for i, side in ends])
    pairs = cKDTree(tip).query_pairs(gap * h, output_type="ndarray")
    if not len(pairs):
        return corners
    a, b = pairs[:, 0], pairs[:, 1]
    owner = np.array([i for i, _ in ends])
    step = tip[b] - tip[a]
    length = np.maximum(np.linalg.norm(step, axis=1), 1e-300)
    along_a = np.einsum("pd,pd->p", ahead[a], step)
    along_b = -np.einsum("pd,pd->p", ahead[b], step)
    side = np.sqrt(np.maximum(length**2 - np.minimum(along_a, along_b) ** 2, 0.0))
    facing = (
        (along_a >= cos_gap * length)
        & (along_b >= cos_gap * length)
        & ((length <= SHORT_GAP * h) | (side <= GAP_SIDE * h))
        & (np.einsum("pd,pd->p", ahead[a], ahead[b]) <= -cos_corner)
        & (owner[a] != owner[b])
    )
    taken = np.zeros(len(ends), dtype=bool)
    added = []
    for p in np.argsort(np.where(facing, length, np.inf))[: int(facing.sum())]:
        if taken[a[p]] or taken[b[p]]:
            continue
        taken[a[p]] = taken[b[p]] = True
        k = len(corners) + len(added)
        added.append((tip[a[p]] + tip[b[p]]) / 2)
        for i, side in (ends[a[p]], ends[b[p]]):
            at = list(fitted[i].corners)
            at[side] = k
            fitted[i].corners = tuple(at)
            ids, closed, _ = curves[i]
            curves[i] = (ids, closed, tuple(at))
    if not added:
        return corners
    return np.vstack([corners.reshape(-1, 3), np.asarray(added)])


def extend_free_ends(
    nodes, curves, fitted, corners, indices, *, support, h, tolerance
) -> list[Curve]:
    """Lead each free curve end on along its way ahead as far as the cloud's points of
    some sharpness (``support``: below the detection threshold too) go on, every
    SUPPORT_STEP h within SUPPORT_RADIUS h, up to EXTEND h: the last h or two of an edge
    before a corner or a gap are often detected too weakly to chain."""
    if not len(support):
        return fitted
    tree = cKDTree(support)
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
            fitted[i] = fit_curve(
                nodes, curves[i], corners, indices[i], h=h, tolerance=tolerance, tips=tuple(tips)
            )
    return fitted


def refine_corners(curves, corners, h: float) -> np.ndarray:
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
        if x is not None and np.linalg.norm(x - corners[k]) <= REFINE * h:
            corners[k] = x
            moved.append(k)
    return np.asarray(moved, dtype=np.int64)


def _circle_in_plane(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float] | None:
    """(cx, cy, radius) of the algebraic least-squares circle through plane points."""
    A = np.stack([x, y, np.ones_like(x)], axis=1)
    sol = np.linalg.lstsq(A, x * x + y * y, rcond=None)[0]
    cx, cy = sol[0] / 2, sol[1] / 2
    r2 = sol[2] + cx * cx + cy * cy
    if not r2 > 0:
        return None
    return float(cx), float(cy), float(np.sqrt(r2))


def _fits(dist: np.ndarray, tol: float) -> bool:
    return bool(np.sqrt(np.mean(dist**2)) <= tol and dist.max() <= 4.0 * tol)


def _smooth(polyline: np.ndarray, closed: bool) -> np.ndarray:
    """One pass of a [1, 2, 1] / 4 filter; open ends stay where they are."""
    if len(polyline) < 3:
        return polyline
    if closed:
        return (np.roll(polyline, 1, axis=0) + 2 * polyline + np.roll(polyline, -1, axis=0)) / 4
    out = polyline.copy()
    out[1:-1] = (polyline[:-2] + 2 * polyline[1:-1] + polyline[2:]) / 4
    return out
