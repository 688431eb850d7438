"""How well traced curves match a generated part's exact sharp curves (``mslnet eval --curves``).

The generator knows its sharp curves as mesh edges (``LabeledCloud.sharp_segments``);
``true_curves`` chains them into curves, split where three or more meet or the direction turns
by more than the corner angle (the rule ``trace_curves`` splits by), and names those points the
true corners. ``curve_metrics`` scores a ``Curves`` against them, every distance in units of the
part's nominal spacing h (the BENCHMARKS.md ``sqrt(area / n)``):

- accuracy: mean distance from the traced curves (sampled every h / 10) to the true edges;
- completeness: share of the true edge length within 1 h of a traced curve;
- fragmentation: over the true curves a traced curve covers, the mean number of traced curves
  covering each (a part of at least 1 h of it within 1 h), 1 at best; ``curve_ratio`` is the
  plain count of traced curves over true ones;
- corner recall and precision: true corners with a traced corner within 2 h, and the reverse.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from mslcore.evaluation.metrics import column_means

__all__ = ["CURVE_COLUMNS", "TrueCurves", "curve_metrics", "evaluate_curves", "true_curves"]

CURVE_COLUMNS = (
    "accuracy_h",
    "completeness",
    "fragmentation",
    "curve_ratio",
    "corner_recall",
    "corner_precision",
    "n_true",
    "n_traced",
    "trace_s",
)
STEP = 0.1  # h between samples of the curves measured
NEAR = 1.0  # h: a true point counts as found within this of a traced curve
CORNER_NEAR = 2.0  # h


class TrueCurves(NamedTuple):
    """A part's sharp curves: ``segments`` (k, 2, 3), ``curve`` (k,) the curve of each, the
    number of curves, and ``corners`` (c, 3)."""

    segments: np.ndarray
    curve: np.ndarray
    n_curves: int
    corners: np.ndarray


def true_curves(segments: np.ndarray, *, corner_angle: float = 40.0) -> TrueCurves:
    """Chain sharp mesh edges (k, 2, 3) into curves; split at vertices of degree other than
    two and where the two edges meeting turn by more than ``corner_angle`` degrees."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    segments = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 3)
    k = len(segments)
    if k == 0:
        return TrueCurves(segments, np.zeros(0, dtype=np.int64), 0, np.zeros((0, 3)))
    vertices, ends = np.unique(segments.reshape(-1, 3), axis=0, return_inverse=True)
    ends = ends.reshape(k, 2)
    degree = np.bincount(ends.ravel(), minlength=len(vertices))
    # incidences sorted by vertex: a degree-2 vertex's two edges are consecutive
    order = np.argsort(ends.ravel(), kind="stable")
    vertex_of = ends.ravel()[order]
    first = np.flatnonzero(np.r_[True, np.diff(vertex_of) > 0])
    two = first[degree[vertex_of[first]] == 2]
    a, b = order[two] // 2, order[two + 1] // 2
    va = vertex_of[two]
    # direction of travel through the vertex: away from it along b, towards it along a
    other_a = np.where(ends[a, 0] == va, ends[a, 1], ends[a, 0])
    other_b = np.where(ends[b, 0] == va, ends[b, 1], ends[b, 0])
    into = vertices[va] - vertices[other_a]
    out = vertices[other_b] - vertices[va]
    cos = np.einsum("pd,pd->p", into, out) / np.maximum(
        np.linalg.norm(into, axis=1) * np.linalg.norm(out, axis=1), 1e-300
    )
    smooth = cos >= np.cos(np.radians(corner_angle))
    graph = sp.coo_matrix((np.ones(int(smooth.sum())), (a[smooth], b[smooth])), shape=(k, k))
    n_curves, curve = connected_components(graph.tocsr(), directed=False)
    corner = (degree >= 3) | np.isin(np.arange(len(vertices)), va[~smooth])
    return TrueCurves(segments, curve.astype(np.int64), int(n_curves), vertices[corner])


def _sample_segments(segments: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` along each segment (mid-points of equal pieces), and their owner."""
    a, b = segments[:, 0], segments[:, 1]
    length = np.linalg.norm(b - a, axis=1)
    counts = np.maximum(np.ceil(length / step).astype(np.int64), 1)
    owner = np.repeat(np.arange(len(segments)), counts)
    starts = np.cumsum(counts) - counts
    t = (np.arange(counts.sum()) - starts[owner] + 0.5) / counts[owner]
    return a[owner] + t[:, None] * (b - a)[owner], owner


def _curve_segments(curves) -> tuple[np.ndarray, np.ndarray]:
    """The traced curves as segments (s, 2, 3) and the curve of each."""
    pieces, owner = [], []
    for i, c in enumerate(curves.curves):
        p = np.vstack([c.points, c.points[:1]]) if c.closed else c.points
        if len(p) >= 2:
            pieces.append(np.stack([p[:-1], p[1:]], axis=1))
            owner.append(np.full(len(p) - 1, i))
    if not pieces:
        return np.zeros((0, 2, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(pieces), np.concatenate(owner)


def curve_metrics(curves, segments: np.ndarray, spacing: float) -> dict:
    """Score traced ``curves`` (a ``Curves``) against a part's sharp segments (k, 2, 3).

    Returns a dict with the ``CURVE_COLUMNS`` (distances in units of ``spacing``); NaN where a
    figure has nothing to measure (accuracy without traced curves, corners on a part with none).
    """
    h = float(spacing)
    truth = true_curves(segments)
    traced, traced_owner = _curve_segments(curves)
    out = dict.fromkeys(CURVE_COLUMNS, float("nan"))
    out.update(n_true=truth.n_curves, n_traced=len(curves.curves), trace_s=curves.seconds)
    out["curve_ratio"] = len(curves.curves) / truth.n_curves if truth.n_curves else float("nan")
    if len(traced) and len(truth.segments):
        samples, _ = _sample_segments(traced, STEP * h)
        exact, _ = _sample_segments(truth.segments, STEP * h / 2)
        out["accuracy_h"] = float(cKDTree(exact).query(samples, workers=-1)[0].mean() / h)
    if len(truth.segments):
        exact, segment = _sample_segments(truth.segments, STEP * h)
        weight = np.linalg.norm(np.diff(truth.segments, axis=1)[:, 0], axis=1)
        per_sample = weight[segment] / np.bincount(segment, minlength=len(weight))[segment]
        if len(traced):
            samples, sample_owner = _sample_segments(traced, STEP * h / 2)
            dist, nearest = cKDTree(samples).query(exact, workers=-1)
            found = dist <= NEAR * h
        else:
            found, nearest, sample_owner = np.zeros(len(exact), bool), None, None
        out["completeness"] = float(per_sample[found].sum() / per_sample.sum())
        if found.any():
            owner_curve = traced_owner[sample_owner[nearest[found]]]
            true_curve = truth.curve[segment[found]]
            covered = np.zeros((truth.n_curves, len(curves.curves)))
            np.add.at(covered, (true_curve, owner_curve), per_sample[found])
            counts = (covered >= h).sum(axis=1)
            out["fragmentation"] = float(counts[counts > 0].mean()) if (counts > 0).any() else 1.0
    corners = np.asarray(curves.corners).reshape(-1, 3)
    if len(truth.corners):
        if len(corners):
            dist, _ = cKDTree(corners).query(truth.corners)
            out["corner_recall"] = float(np.mean(dist <= CORNER_NEAR * h))
        else:
            out["corner_recall"] = 0.0
    if len(corners):
        if len(truth.corners):
            dist, _ = cKDTree(truth.corners).query(corners)
            out["corner_precision"] = float(np.mean(dist <= CORNER_NEAR * h))
        else:
            out["corner_precision"] = 0.0
    return out


def evaluate_curves(clouds, detect, *, progress: bool = False) -> list[dict]:
    """Trace and score generated clouds: ``clouds`` yields ``LabeledCloud``s, ``detect(points)``
    answers a ``Detection``. Returns one ``curve_metrics`` dict per cloud with a ``cloud`` name;
    parts without sharp curves are scored too (their curves, if any, are all spurious)."""
    from tqdm import tqdm

    from mslcore.curves import trace_curves

    rows = []
    for cloud in tqdm(clouds, desc="curves", unit="cloud", disable=not progress):
        detection = detect(cloud.points)
        curves = trace_curves(cloud.points, detection)
        rows.append(
            {"cloud": cloud.name, **curve_metrics(curves, cloud.sharp_segments, cloud.spacing)}
        )
    return rows


def aggregate_curves(rows: list[dict]) -> dict:
    """Per column, the mean over the clouds (NaN-aware), and the number of clouds."""
    return column_means(rows, CURVE_COLUMNS)


def curve_sets(
    set_names,
    *,
    model,
    normals: str,
    device: str = "cpu",
    n_shapes: int | None,
    n_points: int | None,
    workers: int,
) -> list[dict]:
    """``mslnet eval --curves``: per generated set, trace the model's detections (standard band,
    the card's threshold) and score the curves; real sets have no curve truth and are skipped."""
    from mslcore.config import DetectConfig
    from mslcore.evaluation.sets import spec_clouds
    from mslcore.pipeline import detect
    from mslcore.training.synthetic import TEST_SETS

    config = DetectConfig(normals=normals, device=device)
    tables = []
    for name in set_names:
        if name not in TEST_SETS:
            continue
        spec = TEST_SETS[name]
        seeds = list(spec["seeds"])[:n_shapes]
        clouds = spec_clouds(spec, seeds, n_points, workers)
        rows = evaluate_curves(clouds, lambda p: detect(p, config=config, model=model))
        tables.append(
            {"set": name, "n_clouds": len(rows), "row": aggregate_curves(rows), "per_cloud": rows}
        )
    return tables


CURVE_HEADERS = {
    "accuracy_h": "distance (h)",
    "completeness": "completeness",
    "fragmentation": "fragmentation",
    "curve_ratio": "curves / true",
    "corner_recall": "corner recall",
    "corner_precision": "corner precision",
    "n_true": "true curves",
    "n_traced": "traced curves",
    "trace_s": "trace s",
}


def format_curves_markdown(tables: list[dict]) -> str:
    """The curves table of ``mslnet eval --curves``: a row per generated set."""
    lines = [
        "",
        "### curves (trace_curves on the mslnet detections, against the generator's exact edges)",
        "",
        "Means over a set's clouds (parts without sharp curves count in traced curves only). "
        "Distance: mean from the traced curves to the true edges; completeness: share of the "
        "true edge length within 1 h of a curve; fragmentation: traced curves per covered true "
        "curve; corners within 2 h.",
        "",
        "| set | clouds | " + " | ".join(CURVE_HEADERS.values()) + " |",
        "|" + "---|" * (len(CURVE_HEADERS) + 2),
    ]
    for table in tables:
        row = table["row"]
        cells = [f"{row[c]:.3f}" if np.isfinite(row[c]) else "–" for c in CURVE_HEADERS]
        lines.append(f"| {table['set']} | {table['n_clouds']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
