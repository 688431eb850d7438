"""The accuracy tables of BENCHMARKS.md (``mslnet eval``), one per test set, a row per method.

Sets (``mslcore.evaluation.sets``): the generated ones (``TEST_SETS``, fixed seeds) and the
labeled real models of the shared data folder. Methods (``mslcore.evaluation.methods``): our
model(s) at the model card's threshold (``mslnet-thin``: the thin-band output, when the model has
one), PCA surface variation and CGAL's VCM (parameter and threshold calibrated on the generator's
*validation* seeds, never on a test set), and the stored predictions of other methods where a set
has them, all scored by ``mslcore.evaluation.metrics.cloud_metrics`` on the same points.

Columns follow the paper's Table II (D_P, D_G, D_mean, Accuracy, Precision, Recall, FPR) plus F1,
MCC and AUC, each the mean over the clouds of a set. Precision is TP/(TP+FP), what the paper's
Eq. 14 calls "Recall"; Recall here is TP/(TP+FN).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from mslcore.evaluation.datasets import EvalCloud
from mslcore.evaluation.methods import Method
from mslcore.evaluation.metrics import cloud_metrics, column_means

__all__ = [
    "COLUMNS",
    "SetResult",
    "aggregate",
    "evaluate",
    "reliability_curve",
    "roc_curve",
    "summary",
]

COLUMNS = ("D_P", "D_G", "D_mean", "accuracy", "precision", "recall", "FPR", "F1", "MCC", "AUC")
"""Table columns, in order: Table II of the paper, then F1, MCC, AUC."""

CURVE_POINTS_PER_CLOUD = 5_000


@dataclass
class SetResult:
    """Per-cloud metrics of every method on one set, and subsamples for the curves."""

    name: str
    clouds: list[str] = field(default_factory=list)
    metrics: dict[str, list[dict]] = field(default_factory=dict)
    thresholds: dict[str, float] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)
    curve_scores: dict[str, list[np.ndarray]] = field(default_factory=dict)
    curve_labels: dict[str, list[np.ndarray]] = field(default_factory=dict)
    probabilistic: set = field(default_factory=set)
    seconds: float = 0.0


# --------------------------------------------------------------------------- curves


def roc_curve(labels: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ROC points (FPR, TPR) at every distinct score, from (0, 0) to (1, 1).

    Parameters
    ----------
    labels : (n,) bool
    scores : (n,) float, higher = more likely sharp

    Returns
    -------
    fpr, tpr : (m,) float64
    """
    labels, scores = np.asarray(labels, bool), np.asarray(scores, dtype=np.float64)
    if labels.shape != scores.shape or labels.ndim != 1:
        raise ValueError(
            f"labels and scores must be equal-length vectors, got {labels.shape}, {scores.shape}"
        )
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], labels[order]
    last = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]  # last index of each distinct score
    tp = np.cumsum(y)[last]
    fp = (last + 1) - tp
    n_pos, n_neg = max(int(y.sum()), 1), max(int((~y).sum()), 1)
    return np.r_[0.0, fp / n_neg], np.r_[0.0, tp / n_pos]


def reliability_curve(
    labels: np.ndarray, probabilities: np.ndarray, *, bins: int = 10
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Reliability diagram data: per probability bin, the mean prediction and the sharp fraction.

    Parameters
    ----------
    labels : (n,) bool
    probabilities : (n,) float in [0, 1]
    bins : int
        Equal-width bins over [0, 1].

    Returns
    -------
    mean_probability, observed_fraction, counts : (bins,) arrays (NaN in empty bins)
    ece : float, expected calibration error (count-weighted mean |observed - predicted|).
    """
    labels = np.asarray(labels, bool)
    p = np.clip(np.asarray(probabilities, dtype=np.float64), 0.0, 1.0)
    which = np.minimum((p * bins).astype(np.int64), bins - 1)
    counts = np.bincount(which, minlength=bins).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_p = np.bincount(which, weights=p, minlength=bins) / counts
        observed = np.bincount(which, weights=labels.astype(np.float64), minlength=bins) / counts
    filled = counts > 0
    ece = float(
        np.sum(counts[filled] * np.abs(observed[filled] - mean_p[filled])) / max(counts.sum(), 1)
    )
    return mean_p, observed, counts, ece


# --------------------------------------------------------------------------- evaluation


def _record(
    result: SetResult,
    method: str,
    cloud: EvalCloud,
    scores: np.ndarray,
    threshold: float,
    rng: np.random.Generator,
    predicted: np.ndarray | None = None,
) -> None:
    scores = np.asarray(scores, dtype=np.float64)
    metrics = cloud_metrics(cloud.points, cloud.labels, scores, threshold, predicted)
    result.metrics.setdefault(method, []).append({"cloud": cloud.name, **metrics})
    result.thresholds[method] = float(threshold)
    pick = np.arange(len(scores))
    if len(pick) > CURVE_POINTS_PER_CLOUD:
        pick = rng.choice(len(scores), CURVE_POINTS_PER_CLOUD, replace=False)
    result.curve_scores.setdefault(method, []).append(scores[pick].astype(np.float32))
    result.curve_labels.setdefault(method, []).append(cloud.labels[pick])


def evaluate(
    set_name: str,
    clouds: Iterator[EvalCloud],
    methods: Sequence[Method],
    *,
    peers: bool = True,
    progress: bool = True,
    total: int | None = None,
) -> SetResult:
    """Score every method (and the stored peer predictions) on every cloud of a set.

    Parameters
    ----------
    set_name : str
    clouds : iterable of EvalCloud
    methods : the rows to compute
    peers : also score the clouds' stored predictions (rows ``peer:<method>``, threshold 0.5)
    progress : show a tqdm bar
    total : number of clouds, for the bar

    Returns
    -------
    SetResult
    """
    from tqdm import tqdm

    result = SetResult(set_name)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for cloud in tqdm(
        clouds, desc=set_name, total=total, unit="cloud", disable=not progress, file=sys.stderr
    ):
        result.clouds.append(cloud.name)
        for method in methods:
            scores = method.score(cloud.points)
            predicted = None if method.label is None else method.label(cloud.points)
            _record(result, method.name, cloud, scores, method.threshold, rng, predicted)
            result.notes[method.name] = method.note
            if method.probabilistic:
                result.probabilistic.add(method.name)
        if peers:
            for peer, scores in cloud.peers.items():
                _record(result, f"peer:{peer}", cloud, scores, 0.5, rng)
    result.seconds = time.perf_counter() - start
    return result


def aggregate(per_cloud: list[dict]) -> dict:
    """Mean of every column over the clouds (NaN-aware), plus ``n_clouds``."""
    return column_means(per_cloud, COLUMNS)


def summary(result: SetResult) -> dict:
    """JSON-ready table of a set: rows per method, with thresholds, notes and ECE."""
    rows = {}
    for method, per_cloud in result.metrics.items():
        row = {"threshold": result.thresholds[method], **aggregate(per_cloud)}
        if method in result.probabilistic:
            row["ECE"] = reliability_curve(
                np.concatenate(result.curve_labels[method]),
                np.concatenate(result.curve_scores[method]),
            )[3]
        if result.notes.get(method):
            row["note"] = result.notes[method]
        rows[method] = row
    return {
        "set": result.name,
        "n_clouds": len(result.clouds),
        "seconds": round(result.seconds, 1),
        "rows": rows,
        "per_cloud": result.metrics,
    }
