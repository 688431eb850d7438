"""Sharp points to curves: the feature network as lines, circular arcs, circles and polylines.

``trace_curves`` works on the sharp points of a ``Detection`` only (a few per cent of a cloud),
in the spacing unit h, with array operations throughout (loops run over curves, never points);
it answers a ``Curves`` (``mslcore.curve_result``):

1. **Centre line** (``mslcore.curve_chains``, as are steps 2 and 3). The sharp band, about 2 h
   wide, is contracted onto its centre line: each sharp point moves onto the principal line of
   its sharpness-weighted neighbourhood (a few rounds, fixed neighbours), then, where its
   neighbourhood's normals fall into two faces, onto the intersection of the two planes fitted
   to them (the edge itself: the band's centroid of a convex edge lies inside the solid).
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
   the point nearest to those lines; free ends whose fitted ways ahead face each other across
   a gap are paired; two curves meeting alone at a corner (or so paired) where they turn by
   less than the corner angle are joined; a free end is led on along its way ahead as far as
   points of some sharpness (below the threshold too) go on.

A tiled detection (``Detection.tiles`` > 1) already answers for the whole cloud in input order,
so one trace over all its sharp points gives curves that cross tile borders whole: there is
nothing to stitch.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from mslcore.curve_chains import (
    contract,
    links,
    make_nodes,
    small_loops,
    split_turns,
    tangents,
    walk_chains,
)
from mslcore.curve_ends import assemble
from mslcore.curve_fit import (
    bridge_free_ends,
    extend_free_ends,
    fit_curve,
    merge_smooth,
    refine_corners,
)
from mslcore.curve_result import KINDS, Curve, Curves
from mslcore.duplicates import find_copies
from mslcore.errors import ErrorCode, InputError, as_points
from mslcore.result import Detection

__all__ = ["Curve", "Curves", "trace_curves"]

SUPPORT = 0.5  # of the detection threshold: the sharpness of the points a free end is led on by
MIN_CHAIN = 3  # nodes of a chain, at least
TRACE_PARTS = 6  # the parts of a trace that report its progress
BRIDGE_ANGLE = 30.0  # degrees: how far each end's way ahead may point beside the other


def trace_curves(
    points: np.ndarray,
    detection: Detection,
    *,
    spacing: float | None = None,
    corner_angle: float = 40.0,
    gap: float = 10.0,
    min_length: float = 2.0,
    tolerance: float = 0.3,
    progress: Callable[[float], None] | None = None,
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
        beyond SHORT_GAP h only where each lies within GAP_SIDE h of the other's way ahead),
        and so are the free ends of fitted curves whose tangents point at each other (within
        BRIDGE_ANGLE degrees).
    min_length : float
        Curves shorter than this many h, meeting no corner, are left out (stray detections).
    tolerance : float
        RMS deviation, in h, up to which a curve is fitted as a line or an arc (its largest
        deviation may be four times this).
    progress : called with the fraction of the trace's steps done, after each of them (a
        job's progress moves through a long trace: 75 s of a 10M-point scan's).

    Returns
    -------
    Curves
        The curves (points (m, 3), closed, kind, fit, the input indices each explains: every
        copy of a point traced once, ``mslcore.duplicates``) and the corners (c, 3), in the
        file's coordinates (``points`` + ``detection.origin`` where the points are offsets).
    """
    start = time.perf_counter()
    points = as_points(points, keep_float32=True)  # the sharp rows are widened, not the cloud
    if not isinstance(detection, Detection):
        raise InputError(
            "detection must be the Detection that detect returned", ErrorCode.BAD_INPUT
        )
    if len(points) != detection.n_points:
        raise InputError(
            f"points ({len(points)}) and detection ({detection.n_points}) differ in length",
            ErrorCode.BAD_SHAPE,
        )
    for name, value, low, high in (
        ("corner_angle", corner_angle, 0.0, 180.0),
        ("gap", gap, 0.0, np.inf),
        ("min_length", min_length, 0.0, np.inf),
        ("tolerance", tolerance, 0.0, np.inf),
    ):
        if not (np.isfinite(value) or high == np.inf) or not low < value < high:
            raise InputError(
                f"{name} must lie in ({low:g}, {high:g}), got {value!r}", ErrorCode.BAD_INPUT
            )
    h = spacing if spacing is not None else detection.spacing
    if h is None or not h > 0:
        from mslcore.features import rough_spacing

        h = rough_spacing(points) if spacing is None else h
    if not (np.isfinite(h) and h > 0):
        raise InputError(
            f"spacing must be a positive finite number, got {spacing!r}", ErrorCode.BAD_INPUT
        )
    h = float(h)
    sharp = np.flatnonzero(np.asarray(detection.labels, dtype=bool))
    sharpness = np.asarray(detection.sharpness)
    # exact copies of a point share its answer (``detect``): traced once, explained together
    copies = find_copies(points[sharp])
    traced = sharp if copies is None else sharp[copies.firsts]
    # each array is taken at the sharp rows before it is widened: no float64 copy of the cloud
    curves, corners = _trace(
        np.asarray(points[traced], dtype=np.float64),
        sharpness[traced].astype(np.float64),
        np.asarray(detection.normals[traced], dtype=np.float64),
        traced,
        h=h,
        cos_corner=float(np.cos(np.radians(corner_angle))),
        gap=gap,
        tolerance=tolerance,
        support=np.asarray(
            points[_at_least(sharpness, SUPPORT * detection.threshold)], dtype=np.float64
        ),
        report=progress or (lambda _fraction: None),
    )
    curves = [c for c in curves if c.closed or c.length >= min_length * h or max(c.corners) >= 0]
    if copies is not None:
        for curve in curves:
            first = np.searchsorted(traced, curve.indices)  # positions in copies.firsts
            curve.indices = sharp[np.isin(copies.of, first)]
    curves.sort(key=lambda c: -c.length)
    counts = {kind: sum(c.kind == kind for c in curves) for kind in KINDS}
    traced = Curves(curves, corners, h, time.perf_counter() - start, counts)
    return traced if detection.origin is None else traced.moved(detection.origin)


def _at_least(values: np.ndarray, floor: float) -> np.ndarray:
    """``values >= floor`` as float64 compares them, without a float64 copy of float32 values:
    against the smallest float32 at or above ``floor``."""
    if values.dtype != np.float32:
        return values >= floor
    low = np.float32(floor)
    if float(low) < floor:
        low = np.nextafter(low, np.float32(np.inf))
    return values >= low


def _trace(P, weight, normals, sharp, *, h, cos_corner, gap, tolerance, support, report):
    """Steps 1-5 on the sharp points ``P`` (m, 3) (input indices ``sharp``), their sharpness
    ``weight`` and ``normals``: the curves (before the short ones are dropped) and corners;
    ``report(fraction)`` after each part of them."""
    fits = {"h": h, "tolerance": tolerance}
    if len(P) < 3:
        return [], np.zeros((0, 3))
    X = contract(P, weight, normals, h)
    report(1 / TRACE_PARTS)
    nodes, owner = make_nodes(X, h)
    if len(nodes) < 2:
        return [], np.zeros((0, 3))
    loops, taken = small_loops(nodes, owner, P, h)
    tangent, linear = tangents(nodes, h)
    linear &= ~taken
    linked = links(nodes, tangent, linear, h, cos_corner)
    report(2 / TRACE_PARTS)
    order, starts, closed = walk_chains(linked)
    # chains of one or two nodes are duplicates beside a chain or scraps where curves
    # meet: their nodes count with the tangent-less ones
    lengths = np.diff(starts)
    loose = ~linear
    loose[order[np.repeat(lengths < MIN_CHAIN, lengths)]] = True
    loose &= ~taken
    chains = []
    for t in np.flatnonzero(lengths >= MIN_CHAIN):
        chains += split_turns(nodes, order[starts[t] : starts[t + 1]], bool(closed[t]), cos_corner)
    curves, corners = assemble(nodes, chains, loose, h=h, cos_corner=cos_corner, gap=gap)
    report(3 / TRACE_PARTS)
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
    out = [fit_curve(nodes, curve, corners, idx, **fits) for curve, idx in zip(curves, indices)]
    report(4 / TRACE_PARTS)
    moved = refine_corners(out, corners, h)
    for i, curve in enumerate(curves):
        if np.isin(curve[2], moved).any():
            out[i] = fit_curve(nodes, curve, corners, indices[i], **fits)
    cos_gap = float(np.cos(np.radians(BRIDGE_ANGLE)))
    corners = bridge_free_ends(
        curves, out, corners, h=h, gap=gap, cos_gap=cos_gap, cos_corner=cos_corner
    )
    report(5 / TRACE_PARTS)
    curves, out, corners, indices = merge_smooth(
        nodes, curves, out, corners, indices, cos_corner=cos_corner, **fits
    )
    out = extend_free_ends(nodes, curves, out, corners, indices, support=support, **fits)
    return out, corners
